"""Fingerprints of compiled ``mujoco.MjModel`` s (for tests/test_mjspec_builders.py).

:func:`fields` maps every numeric field of a model to its value: each ``numpy.ndarray`` and ``int`` / ``float`` /
``bool`` attribute of ``MjModel``, the name, path and text buffers, and the fields of ``opt``, ``stat`` and
``vis`` (rendering settings: offscreen size, clip planes, headlight). :func:`fingerprint` is a SHA-256 over them
(name, dtype, shape and bytes of each, in sorted order), its first 16 hex digits.
"""
from __future__ import annotations

import hashlib

import numpy as np


def _struct_fields(prefix: str, obj, out: dict) -> None:
    for n in dir(obj):
        if n.startswith("_") or n[0].isupper():
            continue
        v = getattr(obj, n)
        if callable(v):
            continue
        if isinstance(v, (int, float, bool, np.ndarray)):
            out[f"{prefix}.{n}"] = np.asarray(v)
        else:
            _struct_fields(f"{prefix}.{n}", v, out)


def fields(model) -> dict:
    """``{name: numpy array}`` of every numeric field of ``model`` (module docstring)."""
    out = {}
    for n in dir(model):
        if n.startswith("_"):
            continue
        v = getattr(model, n)
        if isinstance(v, np.ndarray) or (isinstance(v, (int, float, bool)) and not callable(v)):
            out[n] = np.asarray(v)
        elif isinstance(v, bytes):
            out[n] = np.frombuffer(v, np.uint8)
    for s in ("opt", "stat", "vis"):
        _struct_fields(s, getattr(model, s), out)
    return out


def fingerprint(model) -> str:
    """SHA-256 (16 hex digits) over :func:`fields`."""
    h = hashlib.sha256()
    for n, a in sorted(fields(model).items()):
        a = np.ascontiguousarray(a)
        h.update(f"{n}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]
