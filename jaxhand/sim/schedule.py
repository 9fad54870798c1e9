"""The control schedule of a validation, as pure functions of the model's :class:`~jaxhand.sim.model.Layout`,
the :class:`~jaxhand.sim.config.ValidationConfig` and one candidate (JAX; the same values for both engines).

Per candidate (:class:`jaxhand.planning.GraspCandidates`: wrist pose = hand base frame pose in the world,
approach direction, pre-shape ``q_pre`` and closing targets ``q_close``), the controls at step ``t``:

  approach  ``approach_steps``: the mount moves from ``wrist_pos - approach_distance * approach`` to
            ``wrist_pos`` (smoothstep), fingers held at ``q_pre``;
  close     ``close_steps``: finger targets go from ``q_pre`` to ``q_close`` (smoothstep);
  lift      ``lift_steps``: the mount rises ``lift_height`` along world +z (smoothstep);
  hold      ``hold_steps``: nothing changes;
  disturb   6 x ``disturb_steps``: a force of ``disturb_accel * object mass`` newtons on the object along
            +x, -x, +y, -y, +z, -z (world), one direction after the other (the DexGraspNet / BODex test of
            holding against gravity in six directions, here on top of real gravity).

Two hands (:class:`jaxhand.planning.BimanualCandidates`) follow the same schedule in the same steps.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxhand.planning.candidates import BimanualCandidates, GraspCandidates
from jaxhand.sim.config import ValidationConfig
from jaxhand.sim.model import Layout
from jaxhand.world import mjcf as _mjcf

__all__ = ["DIRECTIONS", "smooth", "hand_parts", "whole", "sanitize", "controls_at", "initial_qpos", "controls"]

DIRECTIONS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float32)
"""The six disturbance directions (world), in the order they are applied."""


def smooth(x):
    """Smoothstep of ``x`` clipped to [0, 1]."""
    x = jnp.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def hand_parts(c) -> tuple:
    """Per-hand :class:`GraspCandidates` of candidates ``c`` (batched or one row)."""
    return c.hands() if isinstance(c, BimanualCandidates) else (c,)


def whole(parts):
    """Per-hand candidates back into one (:class:`GraspCandidates`) or two hands' (:class:`BimanualCandidates`)."""
    return parts[0] if len(parts) == 1 else BimanualCandidates(*parts)


def sanitize(c):
    """(candidates with non-finite rows replaced by a safe stand-in, invalid [B] bool); a row of two hands
    is invalid when either hand's is, and then both get their stand-in (the second hand 0.3 m along +y)."""
    parts = hand_parts(c)
    bad = jnp.zeros(parts[0].wrist_pos.shape[0], bool)
    for p in parts:
        for x in (p.wrist_pos, p.wrist_quat, p.approach, p.q_pre, p.q_close):
            bad = bad | ~jnp.all(jnp.isfinite(x), axis=-1)
        bad = bad | (jnp.linalg.norm(p.wrist_quat, axis=-1) < 1e-6) | (jnp.linalg.norm(p.approach, axis=-1) < 1e-6)
    out = []
    for h, p in enumerate(parts):
        safe = GraspCandidates(
            wrist_pos=jnp.asarray([0.0, 0.3 * h, 0.5], jnp.float32) + jnp.zeros_like(p.wrist_pos),
            wrist_quat=jnp.asarray([1.0, 0, 0, 0], jnp.float32) + jnp.zeros_like(p.wrist_quat),
            approach=jnp.asarray([0.0, 0, -1], jnp.float32) + jnp.zeros_like(p.approach),
            q_pre=jnp.zeros_like(p.q_pre), q_close=jnp.zeros_like(p.q_close))
        out.append(jax.tree.map(lambda s, x: jnp.where(bad[:, None], s, x), safe, p))
    return whole(out), bad


def _start(c1: GraspCandidates, cfg: ValidationConfig):
    """One hand's candidate (no batch dim): mount start position, grasp position, mount hinge angles."""
    a = c1.approach / jnp.linalg.norm(c1.approach)
    m6 = _mjcf.mount_qpos(c1.wrist_pos, c1.wrist_quat)
    p0 = c1.wrist_pos - cfg.approach_distance * a
    return p0, c1.wrist_pos, m6[3:]


def controls_at(layout: Layout, cfg: ValidationConfig, c1, t, force):
    """Controls ``[nu]`` float32 at step index ``t`` (float scalar) for one candidate ``c1`` (one row of each
    hand); ``force``: the disturbance magnitude (newtons)."""
    ta, tc, tl, th = cfg.approach_steps, cfg.close_steps, cfg.lift_steps, cfg.hold_steps
    s_app = smooth((t + 1.0) / ta)
    s_cl = smooth((t + 1.0 - ta) / tc)
    s_lift = smooth((t + 1.0 - ta - tc) / tl)
    pieces = []
    for h, p in enumerate(hand_parts(c1)):
        p0, pw, ang = _start(p, cfg)
        pos = p0 + (pw - p0) * s_app + jnp.asarray([0.0, 0.0, cfg.lift_height], jnp.float32) * s_lift
        q = jnp.clip(p.q_pre + (p.q_close - p.q_pre) * s_cl, jnp.asarray(layout.lower[h]), jnp.asarray(layout.upper[h]))
        pieces += [pos, ang, _mjcf.gear_ctrl(q)]
    td = t - (ta + tc + tl + th)
    j = jnp.floor(td / cfg.disturb_steps).astype(jnp.int32)
    on = (td >= 0) & (j < 6)
    f = jnp.where(on, force, 0.0) * jnp.asarray(DIRECTIONS)[jnp.clip(j, 0, 5)]
    # the layout has each hand's 28 controls from hand_ctrl[h] on, in hand order, then the 3 disturbance motors
    return jnp.concatenate(pieces + [f]).astype(jnp.float32)


def initial_qpos(layout: Layout, cfg: ValidationConfig, c1):
    """``[nq]`` float32 initial joint values for one candidate: each mount at its approach start, each hand's
    fingers at ``q_pre`` (within limits), the rest as the model has it."""
    q0 = jnp.asarray(layout.qpos0, jnp.float32)
    for h, p in enumerate(hand_parts(c1)):
        p0, _, ang = _start(p, cfg)
        b = layout.hand_qpos[h]
        q = jnp.clip(p.q_pre, jnp.asarray(layout.lower[h]), jnp.asarray(layout.upper[h]))
        q0 = q0.at[b:b + 3].set(p0).at[b + 3:b + 6].set(ang).at[b + 6:b + 27].set(q)
    return q0


def controls(layout: Layout, cfg: ValidationConfig, c, force):
    """The whole schedule of checked candidates ``c`` ``[B]``: ``(controls [B, T, nu] float32, initial qpos
    [B, nq] float32, invalid [B] bool)``, non-finite candidates replaced by the stand-in (:func:`sanitize`)."""
    c, bad = sanitize(c)
    t = jnp.arange(cfg.total_steps, dtype=jnp.float32)
    ctrl = jax.vmap(lambda c1: jax.vmap(lambda tt: controls_at(layout, cfg, c1, tt, force))(t))(c)
    return ctrl, jax.vmap(lambda c1: initial_qpos(layout, cfg, c1))(c), bad
