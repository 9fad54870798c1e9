"""Grasps with both hands at once (the seed's Figure 9 b: "the humanoid manipulator with two hands moves precisely
to the cube and can grasp it"): a two-palm clamp of a cube, simulated with both hands in one validation model
(:class:`jaxhand.sim.BimanualCandidates`).

Clamp. The two palms press on opposite faces of the cube, fingers straight and pointing horizontally along the
faces, each wrist commanded ``squeeze`` inside its face so that the arm mounts' position servos squeeze the cube
between the palms (``MJCFConfig.mount_kp`` 2000 N/m: 1 cm is 20 N a palm); friction holds it as the mounts lift.
The hands' fingers do not close (``q_pre = q_close``, every finger straight): this hand's thumb rests opposed,
reaching about 5 cm out of the palm, so in a clamp it arches over the cube's top face, and the two thumbs must
pass each other there: each hand's thumb base joint turns its thumb forward (0 rad: the tip 11 cm along the
distal axis) or back (1.4 rad: 3.5 cm behind the base), chosen per hand from ``thumb_grid``.

Frames. For a clamp axis ``n`` (unit, horizontal, along a pair of face normals: the right hand presses from the
``-n`` side, palm normal ``+n``) and a distal direction ``g = +-(n x z)``, the right hand's base frame is
``R = [g, n x g, n]`` (distal, lateral, palm normal; as :mod:`jaxhand.planning.grasp`). The left hand (this project's
left hand is the right one's mirror image, :func:`jaxhand.kinematics.hand.paper_hand`) is the right hand's placement
reflected through the cube's mid-plane normal to ``n``: with ``S = I - 2 n n^T`` and ``M = diag(1, -1, 1)``,
``R_left = S R M``, ``p_left = c + S (p - c)``, the same joint values; then its fingertips, palm and thumb are the
mirror images of the right hand's, so it presses from ``+n`` with its palm normal ``-n``. The two hands' distal
placements and thumb joints are chosen independently, so a pair can stagger its thumbs.

Placement grid per axis and distal direction: the object's centre along each palm's distal axis (``distal_grid``,
right and left independently), the palm centre's height above the cube's centre (``palm_heights``) and each
thumb's base joint (``thumb_grid``). A candidate is feasible when both hands clear the table by
``table_clearance`` (the D-H FK of every capsule end, as :mod:`jaxhand.planning.grasp` checks) at the grasp and the two
hands keep ``hand_clearance`` apart (capsules as chains of spheres, :func:`hand_spheres`). There is no fingertip
IK to solve: the wrist poses follow from the faces, the fingers stay straight. The plan lists feasible candidates
first, then by the palm's height (a lower palm covers more of the face), then by the gap between the hands
(largest first), so a pipeline that validates the first few takes these.

What it does not do: clamps need room on both sides of the cube (on seed 2323's cluttered tables they disturbed a
neighbour twice as often as one hand's top grasps, ``experiments/results/pipeline/pipeline.md``), and other kinds than cubes
have no flat faces for the palms (a tall object would also meet the opposed thumbs).
"""
from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from jaxhand.world import mjcf as _mjcf
from jaxhand.planning.grasp import is_mirror_image, rotation_quat
from jaxhand.planning.candidates import BimanualCandidates, GraspCandidates

__all__ = ["BimanualConfig", "default_config", "BimanualPlan", "plan_bimanual", "BIMANUAL_KINDS",
           "hand_spheres"]

BIMANUAL_KINDS = ("cube",)
"""Object kinds :func:`plan_bimanual` plans for (flat faces for both palms)."""


@dataclasses.dataclass(frozen=True)
class BimanualConfig:
    """Clamp parameters (metres).

    Attributes:
      squeeze: each palm's target lies this far inside its face (the grip, through the mounts' servos).
      distal_grid: the cube centre's offset along each palm's distal axis from the palm centre (each hand
        independently; offsets that differ stagger the opposed thumbs).
      palm_heights: the palm centre's height above the cube's centre (the palm, 7.4 cm broad, lies across
        the face with its little-finger edge down: a low palm reaches below the table on a small cube).
      thumb_grid: radians, the thumb base joint's values tried for each hand (module docstring).
      table_clearance: every capsule of both hands stays this far above the table at the grasp.
      hand_clearance: the two hands' capsules stay this far apart at the grasp (the palms stop at the faces,
        ``squeeze`` short of their targets, so the hands end farther apart than planned; 4 cm cubes leave
        1.8 mm between the hands' capsules at best).
      table_z: m, the table height.
    """

    squeeze: float = 0.01
    distal_grid: tuple = (-0.02, 0.0, 0.02)
    palm_heights: tuple = (0.01, 0.02, 0.03, 0.04)
    thumb_grid: tuple = (0.0, 1.4)
    table_clearance: float = 0.006
    hand_clearance: float = 0.001
    table_z: float = 0.0

    def __post_init__(self):
        for name in ("squeeze", "table_clearance", "hand_clearance"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        for name in ("distal_grid", "palm_heights", "thumb_grid"):
            v = getattr(self, name)
            if len(v) < 1 or not all(math.isfinite(float(x)) for x in v):
                raise ValueError(f"{name} must be a non-empty tuple of finite numbers, got {v!r}")


def default_config() -> BimanualConfig:
    """The documented defaults of :class:`BimanualConfig`."""
    return BimanualConfig()


@dataclasses.dataclass(frozen=True)
class BimanualPlan:
    """Planned two-hand candidates (the fields the pipeline reads of a :class:`jaxhand.planning.grasp.GraspPlan` too).

    Attributes:
      candidates: :class:`jaxhand.sim.BimanualCandidates` ``[N]``.
      feasible: ``[N]`` bool: both hands clear the table and each other (module docstring).
      ik_error: ``[N]`` zeros (no fingertip targets to miss: the fingers stay straight).
      preshape: ``[N]`` "flat"; approach_kind: ``[N]`` "clamp"; wrap: ``[N]`` zeros.
      table_clear: ``[N]`` bool, both hands ``table_clearance`` above the table.
      hand_gap: ``[N]`` metres, the smallest distance between the two hands' capsules (negative: overlap).
      axis: ``[N, 3]`` the clamp axis ``n`` (the right palm's normal). distal: ``[N, 2]`` each hand's
        ``distal_grid`` offset (right, left). palm_height: ``[N]`` metres. thumb: ``[N, 2]`` each hand's
        thumb base joint (radians).
    """

    candidates: BimanualCandidates
    feasible: np.ndarray
    ik_error: np.ndarray
    preshape: np.ndarray
    approach_kind: np.ndarray
    wrap: np.ndarray
    table_clear: np.ndarray
    hand_gap: np.ndarray
    axis: np.ndarray
    distal: np.ndarray
    palm_height: np.ndarray
    thumb: np.ndarray

    def select(self, mask) -> "BimanualPlan":
        """The plan restricted to ``mask`` (bool [N]) or integer indices."""
        idx = np.flatnonzero(mask) if np.asarray(mask).dtype == bool else np.asarray(mask)
        return BimanualPlan(self.candidates[idx], *(getattr(self, f.name)[idx] for f in dataclasses.fields(self)[1:]))


def hand_spheres(hand, q, R, p, config=None, spacing: float = 0.75):
    """Spheres covering the hand's collision capsules (finger links and palm), in the world: each capsule's
    radius, centres along its axis from end to end at most ``spacing`` radii apart (the union then dips at
    most ``1 - sqrt(1 - spacing^2 / 4)`` of a radius below the capsule's surface: 0.07 r, under 1 mm here).

    Args:
      hand: ``HandModel``; q: ``[N, 21]`` joint values; R: ``[N, 3, 3]`` base orientations; p: ``[N, 3]``
        base positions (metres); config: ``MJCFConfig``; spacing: in radii, > 0.
    Returns: ``(centres [N, S, 3], radii [S])`` float64 (S fixed by the hand's link lengths).
    """
    cfg = _mjcf.default_config() if config is None else config
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0 radii, got {spacing!r}")
    fk = hand.fk(jnp.asarray(q, jnp.float32))
    pts = np.asarray(fk.frames, np.float64)[:, 1:, :3, 3].reshape(-1, 5, 4, 3)      # [N, finger, joint, 3]
    cen, rad = [], []

    def along(a, b, r):
        """[N, k, 3] centres from a to b ([N, 3] each; link lengths are the same for every row)."""
        k = max(2, int(np.ceil(float(np.max(np.linalg.norm(b - a, axis=-1))) / (spacing * r))) + 1)
        t = np.linspace(0.0, 1.0, k)
        cen.append(a[:, None] + t[None, :, None] * (b - a)[:, None])
        rad.extend([r] * k)

    for f in range(5):
        radii = cfg.thumb_radius if f == 0 else cfg.finger_radius
        for k in range(3):                          # links MCP -> PIP -> DIP -> tip (as jaxhand.world.mjcf)
            along(pts[:, f, k], pts[:, f, k + 1], radii[k])
    ends, r_palm = _mjcf.palm_points(hand, cfg)
    palm = np.asarray(fk.palm, np.float64)
    world = lambda x: np.einsum("nij,j->ni", palm[:, :3, :3], x) + palm[:, :3, 3]  # noqa: E731
    for a, b in zip(ends[0::2], ends[1::2]):
        along(world(a), world(b), r_palm)
    local = np.concatenate(cen, axis=1)                                                # [N, S, 3]
    return np.einsum("nij,nsj->nsi", np.asarray(R, np.float64), local) + np.asarray(p, np.float64)[:, None], \
        np.asarray(rad, np.float64)


def plan_bimanual(right, left, spec, pos, yaw: float = 0.0, config: BimanualConfig | None = None, *,
                  right_home_xy=(0.0, -0.35)) -> BimanualPlan:
    """Two-palm clamps of a cube (module docstring), every candidate with both hands' wrist poses.

    Args:
      right, left: ``paper_hand("right")`` and ``paper_hand("left")`` (identity mounts; the left must be the
        right one's mirror image).
      spec: ``ObjectSpec`` of a kind in :data:`BIMANUAL_KINDS`.
      pos: ``[3]`` the object's body origin (world, metres); yaw: radians about +z.
      config: :class:`BimanualConfig`.
      right_home_xy: the right hand's home (world xy): of each pair of faces, the right hand takes the one
        nearer to it.

    Returns: :class:`BimanualPlan`, ``2 axes x 2 distal directions x len(palm_heights) x (len(distal_grid) x
      len(thumb_grid))^2`` candidates, feasible first (module docstring).

    Raises:
      ValueError: a kind without a clamp, bad pose, hands that are not a right hand and its mirror image.
    """
    cfg = default_config() if config is None else config
    if spec.kind not in BIMANUAL_KINDS:
        raise ValueError(f"grasps with both hands are planned for {BIMANUAL_KINDS} (two flat faces for the "
                         f"palms), not for a {spec.kind}")
    if getattr(right, "side", None) != "right" or getattr(left, "side", None) != "left":
        raise ValueError("plan_bimanual takes (right hand, left hand)")
    pos = np.asarray(pos, np.float64)
    if pos.shape != (3,) or not np.all(np.isfinite(pos)) or not math.isfinite(yaw):
        raise ValueError(f"pos must be 3 finite numbers and yaw finite, got {pos!r}, {yaw!r}")
    if not is_mirror_image(left, right):
        raise ValueError("the left hand is not the right hand's mirror image (paper_hand('left') is)")
    half = 0.5 * float(spec.params["edge"])
    ez = np.array([0.0, 0.0, 1.0])
    M = np.diag([1.0, -1.0, 1.0])
    palm_c = _mjcf.palm_frame(right)["centre"]                # the palm's volar face centre (base frame, q = 0)
    home = np.asarray(right_home_xy, np.float64)
    rows = []
    for k in range(2):
        th = yaw + k * math.pi / 2
        n = np.array([math.cos(th), math.sin(th), 0.0])
        if n[:2] @ (pos[:2] - home) < 0:       # the right hand presses from -n: the side nearer its home
            n = -n
        S = np.eye(3) - 2.0 * np.outer(n, n)
        for sg in (1.0, -1.0):
            g = sg * np.cross(n, ez)
            R = np.stack([g, np.cross(n, g), n], axis=-1)      # columns: distal, lateral, palm normal
            for h in cfg.palm_heights:
                # palm face centres squeeze inside the -n face at height h; the cube centre d ahead of them
                face = pos - (half - cfg.squeeze) * n + float(h) * ez
                for dr in cfg.distal_grid:
                    for tr in cfg.thumb_grid:
                        for dl in cfg.distal_grid:
                            for tl in cfg.thumb_grid:
                                p_r = face - float(dr) * g - R @ palm_c
                                p_l = pos + S @ (face - float(dl) * g - R @ palm_c - pos)
                                rows.append((n, R, p_r, S @ R @ M, p_l, dr, dl, h, tr, tl))
    N = len(rows)
    Rr = np.stack([r[1] for r in rows])
    Rl = np.stack([r[3] for r in rows])
    pr = np.stack([r[2] for r in rows])
    pl = np.stack([r[4] for r in rows])
    axis = np.stack([r[0] for r in rows])
    thumbs = np.array([(r[8], r[9]) for r in rows], np.float64)
    qr, ql = np.zeros((N, 21)), np.zeros((N, 21))
    qr[:, 1], ql[:, 1] = thumbs[:, 0], thumbs[:, 1]            # joint 1: thumb_base
    cr, rr = hand_spheres(right, qr, Rr, pr)
    cl, rl = hand_spheres(left, ql, Rl, pl)
    # the spheres include every capsule's end caps, where a capsule's lowest point lies
    low = np.minimum((cr[..., 2] - rr).min(axis=1), (cl[..., 2] - rl).min(axis=1))
    table_clear = low >= cfg.table_z + cfg.table_clearance - 1e-9
    gap = np.full(N, np.inf)
    for b0 in range(0, N, 64):                                 # [64, S, S] distances at a time
        d = np.linalg.norm(cr[b0:b0 + 64, :, None] - cl[b0:b0 + 64, None], axis=-1)
        gap[b0:b0 + 64] = (d - rr[None, :, None] - rl[None, None, :]).reshape(d.shape[0], -1).min(axis=1)
    feasible = table_clear & (gap >= cfg.hand_clearance)
    heights = np.array([r[7] for r in rows], np.float64)
    order = np.lexsort((-gap, heights, ~feasible))             # last key first: feasible, low palm, wide gap
    f32 = lambda x: jnp.asarray(np.asarray(x)[order], jnp.float32)  # noqa: E731
    cands = BimanualCandidates(
        right=GraspCandidates(wrist_pos=f32(pr), wrist_quat=f32(rotation_quat(Rr)), approach=f32(axis),
                              q_pre=f32(qr), q_close=f32(qr)),
        left=GraspCandidates(wrist_pos=f32(pl), wrist_quat=f32(rotation_quat(Rl)), approach=f32(-axis),
                             q_pre=f32(ql), q_close=f32(ql)))
    return BimanualPlan(candidates=cands, feasible=feasible[order], ik_error=np.zeros(N),
                        preshape=np.full(N, "flat"), approach_kind=np.full(N, "clamp"), wrap=np.zeros(N),
                        table_clear=table_clear[order], hand_gap=gap[order], axis=axis[order],
                        distal=np.array([(r[5], r[6]) for r in rows], np.float64)[order],
                        palm_height=heights[order], thumb=thumbs[order])
