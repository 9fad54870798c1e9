"""The verdict of a validation run, the same JAX code for both engines (:class:`Verdict`), and what it reports
(:class:`ValidationResult`).

From the state at three checkpoints: ``close`` (after approach + close), ``hold`` (after the hold, before the
disturbance) and ``end`` (after ``T - 1`` steps, ``T`` the total): with ``p`` the object position and
``rel = R_hand^T (p - p_hand)`` the object in the hand base frame,

  lifted       ``p_z(end) - p_z(initial) >= min_lift``;
  held         ``|rel(end) - rel(hold)| <= max_displacement`` (the disturbance did not move it in the hand;
               with two hands, in both hands' frames: the larger displacement);
  penetration  max over checkpoints of the deepest hand-object contact ``<= max_penetration``;
  table        the lowest point of the hands (finger and palm capsule end caps, from the D-H FK of the
               recorded joint values) at ``close`` and ``hold`` is no deeper than ``max_table_penetration``
               below the table (hand-table contacts are pruned, so this is checked instead of simulated);
  stable       every recorded value finite, every ``|qvel|`` over the whole run ``<= max_speed``, and (C
               engine) no automatic reset by MuJoCo's instability check; candidates with non-finite inputs
               are simulated from a safe stand-in state and reported ``invalid``;

``success = lifted & held & penetration & table & stable & ~invalid``. Reported beside the verdict, not part of
it: what the grasp did to the obstacles (``neighbour_shift``: the largest displacement on the table plane from
its start, ``neighbour_tilt``: the largest lean of an obstacle's vertical axis, both at ``end``).

Checkpoint ``i`` means "the state after ``i`` steps": MJX reads the qpos before scan iteration ``i`` and the
contacts that iteration's ``mjx.step`` computes at that state; the C engine reads rollout state row ``i - 1``
and the contact sensor of row ``i`` (computed during step ``i + 1`` at the same state).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxhand.sim.model import ValidationModel
from jaxhand.world import mjcf as _mjcf

__all__ = ["ValidationResult", "agreement", "Verdict"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ValidationResult:
    """Per-candidate verdicts ``[B]`` (see the module docstring for the criteria).

    Boolean: success, lifted, held, penetration_ok, table_ok, unstable, invalid.
    Float32 metres: lift (object rise at the end), displacement (in the hand over the disturbance),
    penetration (deepest hand-object contact at the checkpoints), table_penetration (deepest hand point below
    the table at close / hold), neighbour_shift (how far the obstacle that moved most is from its start, on
    the table plane, at the end; 0 without obstacles). Float32 radians: neighbour_tilt (the largest lean of an
    obstacle's vertical axis at the end: a bottle knocked over lies at pi/2). The neighbour measures are
    reported, not part of ``success``. Non-finite measures of unstable runs are reported as NaN.
    """

    success: jax.Array
    lifted: jax.Array
    held: jax.Array
    penetration_ok: jax.Array
    table_ok: jax.Array
    unstable: jax.Array
    invalid: jax.Array
    lift: jax.Array
    displacement: jax.Array
    penetration: jax.Array
    table_penetration: jax.Array
    neighbour_shift: jax.Array
    neighbour_tilt: jax.Array

    def numpy(self) -> dict:
        """All fields as NumPy arrays in a dict."""
        return {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}


def agreement(a: ValidationResult, b: ValidationResult) -> float:
    """Fraction of candidates whose success verdicts agree (e.g. MJX vs MuJoCo C)."""
    sa, sb = np.asarray(a.success), np.asarray(b.success)
    if sa.shape != sb.shape:
        raise ValueError(f"results cover different batches: {sa.shape} vs {sb.shape}")
    return float(np.mean(sa == sb))


class Verdict:
    """Verdicts of a :class:`~jaxhand.sim.model.ValidationModel`'s runs from their checkpoint records (module
    docstring). Call it (JAX; jit-able) on records; :meth:`hand_lowest_z` is its table check."""

    def __init__(self, vm: ValidationModel):
        self.config, self.hands, self.layout = vm.config, vm.hands, vm.layout
        self.object_z0, self.obstacle_xy0 = vm.object_z0, vm.obstacle_xy0
        # table check: per finger (MCP/CMC, PIP/MCP, DIP/IP, tip) capsule radii; palm box in the palm frame
        c = vm.mjcf_config
        radii = []
        for f in range(5):
            r1, r2, r3 = c.thumb_radius if f == 0 else c.finger_radius
            radii.append([r1, max(r1, r2), max(r2, r3), r3])
        self.tip_radii = jnp.asarray(np.array(radii, np.float32).reshape(-1))
        palm = [_mjcf.palm_points(h, c) for h in self.hands]
        self.palm_points = [jnp.asarray(pts, jnp.float32) for pts, _ in palm]
        self.palm_radius = float(palm[0][1])

    def hand_lowest_z(self, qpos):
        """``[...]`` lowest z (world) of the hands' capsules (fingers and palm) from joint values ``qpos [...,
        nq]`` (or the hands' first ``27 * hands``: mount + hand each), by the D-H FK of ``jaxhand.kinematics.hand``."""
        qpos = jnp.asarray(qpos)
        low = None
        for h, hand in enumerate(self.hands):
            b = self.layout.hand_qpos[h]
            p, R = _mjcf.mount_pose(qpos[..., b:b + 6])
            fk = hand.fk(qpos[..., b + 6:b + 27])
            pts = fk.frames[..., 1:, :3, 3]                                   # [..., 20, 3] MCP, PIP, DIP, tip
            z = jnp.einsum("...j,...kj->...k", R[..., 2, :], pts) + p[..., None, 2] - self.tip_radii
            pc = (jnp.einsum("...ij,kj->...ki", fk.palm[..., :3, :3], self.palm_points[h])
                  + fk.palm[..., None, :3, 3])
            zc = jnp.einsum("...j,...kj->...k", R[..., 2, :], pc) + p[..., None, 2] - self.palm_radius
            lz = jnp.minimum(jnp.min(z, -1), jnp.min(zc, -1))
            low = lz if low is None else jnp.minimum(low, lz)
        return low

    def __call__(self, records, object_z0=None, obstacle_xy0=None) -> ValidationResult:
        """Verdicts from checkpoint records (see the module docstring). JAX; jit-able.

        Args:
          records: dict with ``qpos [B, 3, nq]``, ``penetration [B, 3]``, ``max_speed [B]``, ``reset [B]``,
            ``invalid [B]`` (as the engines return them).
          object_z0: optional ``[B]`` initial object heights (metres; rows simulated on other object
            hypotheses, :class:`jaxhand.sim.RobustValidator`); default this model's.
          obstacle_xy0: optional ``[B, n_obstacles, 2]`` initial obstacle positions (world xy, metres; rows
            with obstacles at other places); default this model's.
        """
        cfg = self.config
        q = jnp.asarray(records["qpos"], jnp.float32)
        pen_ck = jnp.asarray(records["penetration"], jnp.float32)
        o = self.layout.object_qpos
        p_obj = q[..., o:o + 3]
        z0 = self.object_z0 if object_z0 is None else jnp.asarray(object_z0, jnp.float32)
        lift = p_obj[:, 2, 2] - z0
        disp = None
        for h in range(len(self.hands)):       # with two hands: the object must stay put in both
            b = self.layout.hand_qpos[h]
            p_h, R_h = _mjcf.mount_pose(q[..., b:b + 6])
            rel = jnp.einsum("...ji,...j->...i", R_h, p_obj - p_h)
            d_h = jnp.linalg.norm(rel[:, 2] - rel[:, 1], axis=-1)
            disp = d_h if disp is None else jnp.maximum(disp, d_h)
        pen = jnp.max(pen_ck, axis=-1)
        low = self.hand_lowest_z(q[:, :2])                                  # close, hold
        table_pen = jnp.max(cfg.table_z - low, axis=-1)
        finite = (jnp.all(jnp.isfinite(q), axis=(1, 2)) & jnp.all(jnp.isfinite(pen_ck), axis=1)
                  & jnp.isfinite(table_pen))
        stable = finite & (jnp.asarray(records["max_speed"]) <= cfg.max_speed) & ~jnp.asarray(records["reset"])
        invalid = jnp.asarray(records["invalid"])
        lifted = stable & (lift >= cfg.min_lift)
        held = stable & (disp <= cfg.max_displacement)
        pen_ok = stable & (pen <= cfg.max_penetration)
        table_ok = stable & (table_pen <= cfg.max_table_penetration)
        success = lifted & held & pen_ok & table_ok & ~invalid
        # the neighbours at the end: how far the farthest moved on the table, how far the most tilted one leans
        n_obs = len(self.layout.obstacle_qpos)
        if n_obs:
            a = self.layout.obstacle_qpos[0]
            ob = q[:, 2, a:a + 7 * n_obs].reshape(q.shape[0], n_obs, 7)
            xy0 = self.obstacle_xy0 if obstacle_xy0 is None else jnp.asarray(obstacle_xy0, jnp.float32)
            shift = jnp.max(jnp.linalg.norm(ob[..., :2] - xy0, axis=-1), axis=-1)
            qt = ob[..., 3:7] / jnp.linalg.norm(ob[..., 3:7], axis=-1, keepdims=True)
            up = 1.0 - 2.0 * (qt[..., 1] ** 2 + qt[..., 2] ** 2)         # world z of the body's z axis
            tilt = jnp.max(jnp.arccos(jnp.clip(up, -1.0, 1.0)), axis=-1)
        else:
            shift = tilt = jnp.zeros(q.shape[0], jnp.float32)
        nan = jnp.float32(jnp.nan)
        clean = lambda x: jnp.where(stable, x, nan).astype(jnp.float32)
        return ValidationResult(success=success, lifted=lifted, held=held, penetration_ok=pen_ok,
                                table_ok=table_ok, unstable=~stable | invalid, invalid=invalid, lift=clean(lift),
                                displacement=clean(disp), penetration=clean(pen),
                                table_penetration=clean(table_pen), neighbour_shift=clean(shift),
                                neighbour_tilt=clean(tilt))
