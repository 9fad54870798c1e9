"""Small helpers shared by the MjSpec builders of :mod:`jaxhand.world` and :mod:`jaxhand.sim`.

The builders give MuJoCo decimal numbers: every value is rounded to a fixed number of significant digits
(:func:`rounded`), so the compiled model is a function of those decimal values and of nothing finer (the same
numbers an MJCF text with that many digits states).
"""
from __future__ import annotations

import mujoco
import numpy as np


def rounded(a, digits: int) -> list:
    """The numbers of ``a`` (any shape, flattened) rounded to ``digits`` significant digits, as Python floats."""
    return [float(f"{float(x):.{digits}g}") for x in np.ravel(a)]


def rounded1(x, digits: int) -> float:
    """One number rounded to ``digits`` significant digits."""
    return float(f"{float(x):.{digits}g}")


def new_spec(model_name: str, timestep: float) -> mujoco.MjSpec:
    """An empty MjSpec named ``model_name``: angles in radians, ``timestep`` seconds, the implicitfast
    integrator."""
    spec = mujoco.MjSpec()
    spec.modelname = model_name
    spec.compiler.degree = False
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    return spec
