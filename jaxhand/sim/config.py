"""Schedule, success thresholds and solver options of the grasp validation (:class:`ValidationConfig`), and the
engines it runs on."""
from __future__ import annotations

import dataclasses
import math
from typing import Optional

import numpy as np

__all__ = ["ValidationConfig", "default_config", "fast_config", "ENGINES", "check_engine"]

ENGINES = ("mjx", "c", "warp")
"""The validation's engines: MJX on its JAX backend (``jit(vmap(scan(mjx.step)))``), MuJoCo's C engine
(``mujoco.rollout``) and MJX on MuJoCo Warp (the same program, Warp's kernels; needs the ``warp`` extra)."""


def check_engine(engine: str) -> str:
    """``engine`` if it is one of :data:`ENGINES`, else ValueError."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(repr(e) for e in ENGINES)}, got {engine!r}")
    return engine


@dataclasses.dataclass(frozen=True)
class ValidationConfig:
    """Schedule, success thresholds and solver options of the validation (defaults documented inline).

    Attributes:
      timestep: s, simulation step (5 ms; implicit-in-velocity integration keeps the stiff servos stable).
      approach_steps, close_steps, lift_steps, hold_steps: steps per phase (0.15 s, 0.3 s, 0.3 s, 0.15 s).
      disturb_steps: steps per disturbance direction (6 directions; 0.1 s each). Total 300 steps = 1.5 s.
      approach_distance: m, the mount starts this far back along the approach direction.
      lift_height: m, commanded rise of the mount.
      min_lift: m, the object must end at least this much higher than it started (half the lift: the grasp
        may slip a little, but the object must come off the table with the hand).
      max_displacement: m, bound on the object's displacement in the hand frame over the disturbance
        (DexGraspNet's 2 cm).
      max_penetration: m, bound on the deepest hand-object contact at the checkpoints (soft contacts under a
        servo's stall torque sink a few millimetres; 1 cm means the fingers went through the object).
      max_table_penetration: m, how far below the table the hand may reach (hand-table contact is pruned).
      disturb_accel: m/s^2, disturbance force per kg of object (half of gravity, on top of gravity).
      max_speed: bound on every |qvel| (m/s, rad/s) over the run; above it the run counts as unstable.
      iterations, ls_iterations: constraint solver (Newton) iterations and line-search iterations: few,
        MJX runs the maximum over the whole batch every step.
      cone: "pyramidal" (MJX-friendly) or "elliptic" friction cones.
      object_condim: contact dimensionality of the object geoms (3: sliding friction only, fewer rows).
      max_contact_points, max_geom_pairs: MJX-only numerics (None: off): keep only the deepest contacts /
        the nearest candidate pairs per collision function. They change MJX's dynamics slightly, not C's.
        Default 24 / 12: on an H100 at batch 16k, 1.32x MJX's throughput on a cube with the same verdict
        agreement with C (98.2%), 1.32x on a cup with 90.4% against 90.75% unculled; 16 / 8 ran 12% faster
        still but agreed on 88.5% of the cup candidates (``experiments/results/sim/bench_sim_h100_s6_cup.json``).
      table_z: m, height of the table plane.
    """

    timestep: float = 0.005
    approach_steps: int = 30
    close_steps: int = 60
    lift_steps: int = 60
    hold_steps: int = 30
    disturb_steps: int = 20
    approach_distance: float = 0.05
    lift_height: float = 0.10
    min_lift: float = 0.05
    max_displacement: float = 0.02
    max_penetration: float = 0.01
    max_table_penetration: float = 0.005
    disturb_accel: float = 0.5 * 9.81
    max_speed: float = 50.0
    iterations: int = 4
    ls_iterations: int = 6
    cone: str = "pyramidal"
    object_condim: int = 3
    max_contact_points: Optional[int] = 24
    max_geom_pairs: Optional[int] = 12
    table_z: float = 0.0

    def __post_init__(self):
        for name in ("approach_steps", "close_steps", "lift_steps", "hold_steps", "disturb_steps",
                     "iterations", "ls_iterations"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        for name in ("timestep", "min_lift", "max_displacement", "max_penetration", "max_speed"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        for name in ("approach_distance", "lift_height", "max_table_penetration", "disturb_accel"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.cone not in ("pyramidal", "elliptic"):
            raise ValueError(f"cone must be 'pyramidal' or 'elliptic', got {self.cone!r}")
        if self.object_condim not in (1, 3, 4, 6):
            raise ValueError(f"object_condim must be 1, 3, 4 or 6, got {self.object_condim}")
        for name in ("max_contact_points", "max_geom_pairs"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, (int, np.integer)) or v < 1):
                raise ValueError(f"{name} must be None or a positive int, got {v!r}")

    @property
    def total_steps(self) -> int:
        """Steps of the whole schedule."""
        return (self.approach_steps + self.close_steps + self.lift_steps + self.hold_steps
                + 6 * self.disturb_steps)

    @property
    def checkpoints(self) -> tuple:
        """(close, hold, end) step counts at which the state is recorded."""
        c = self.approach_steps + self.close_steps
        h = c + self.lift_steps + self.hold_steps
        return (c, h, self.total_steps - 1)


def default_config() -> ValidationConfig:
    """Documented defaults (300 steps of 5 ms, Newton 4 / line search 6, pyramidal cones, MJX contacts culled
    to 24 points / 12 pairs per collision function)."""
    return ValidationConfig()


def fast_config() -> ValidationConfig:
    """Fewer solver iterations (Newton 2 / line search 4; contacts culled as the default) for throughput. Not the
    default: it changes the physics in both engines (on an H100 at batch 16k, a cube's grasps held 16% in MuJoCo C
    against 30% with Newton 4) and MJX agreed with C on 88.9% of the verdicts, with 6% of its rollouts unstable;
    check the agreement before relying on it."""
    return ValidationConfig(iterations=2, ls_iterations=4)
