"""Shared test setup: CPU only, float32 JAX (references are float64 NumPy written in the tests)."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")
