"""Grasp candidates for an object of known class, position and size: top and side approaches (the paper's
Figure 9: the hand moves to the top of the detected cube and grasps it), two pre-shapes, wrist poses around
the object, and finger pre-shape / closing targets from fingertip targets solved by ``jaxhand.kinematics.ik.solve``.

Grasp frame. Every candidate is an opposition grasp along a grasp axis ``g`` (unit, horizontal, from the thumb's
contact to the fingers' contacts) through a grasp centre ``c`` on the object, approached along ``a`` (unit, the
direction the hand moves; the palm faces it): ``a = -z`` (world) for a top approach, horizontal toward the
object's axis for a side approach (then ``g`` is horizontal and perpendicular to ``a``). The hand base frame is
``R = [g, a x g, a]`` (distal along the grasp axis, palm normal along the approach), so the thumb and the
fingers close toward each other along the hand's distal axis, as in a human top grasp of a block.

Pre-shapes:
  ``pinch``: thumb against index + middle (tripod); ring and little stay extended.
  ``power``: thumb against all four fingers, their tips spread across the object's face. A bottle's side power
  grasp wraps (``GraspConfig.wrap_angle``): the closing contacts lie around the body past the widest chord and
  the palm rests on it.

Fingertip targets (hand frame): the thumb at ``c - (w_t/2 - squeeze) g``, each finger at
``c + (w_f/2 - squeeze) g + lateral offset`` for the closing targets (``squeeze`` inside the surface, so the
position servos press), and ``open_offset`` outside the surface for the pre-shape; ``w_t/2``, ``w_f/2`` are the
object's surface distances from the axis along -g / +g at that lateral offset and height (box faces, circle
chords, sphere chords; the lateral offset, hand y, is horizontal in a top grasp, so the fingers sit on parallel
chords, and vertical in a side grasp, so they sit on the widest chord at their own heights). A wrapping side
grasp turns each closing contact by the wrap angle around the body, toward its far side. The hand placement
relative to the grasp centre (distal, lateral, palm stand-off) is chosen per candidate from a small grid by the
IK error of both target sets plus penalties for hand points below the table (``table_clearance``); everything is
batched: ``num_candidates x grid`` IK problems in one call.

Object kinds (``jaxhand.world.objects``): cube (top and side, axes along the faces), ball (top), cup / can / bottle
(top across the rim / neck, side across the body; a cup also by rim pinches when ``GraspConfig.rim_pinch`` lists
it), bowl (top: a rim pinch, thumb inside the wall and fingers outside). Positions are the object body
origin (centre of its collision bounding box) in the world; ``yaw`` its rotation about +z.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxhand.world import mjcf as _mjcf
from jaxhand.planning.candidates import GraspCandidates

__all__ = ["GraspConfig", "default_config", "PRESHAPES", "plan_grasps", "grasp_frames", "GraspPlan",
           "rotation_quat", "is_mirror_image"]

PRESHAPES = ("pinch", "power")
_USED = {"pinch": (True, True, True, False, False), "power": (True, True, True, True, True)}
# lateral offsets (m, hand y) of the finger contacts about the grasp centre, index..little
_LATERAL = {"pinch": (-0.011, 0.011, 0.0, 0.0), "power": (-0.027, -0.009, 0.009, 0.027)}


@dataclasses.dataclass(frozen=True)
class GraspConfig:
    """Candidate generation parameters (metres, radians).

    Attributes:
      squeeze: closing targets lie this far inside the contact surface (sets the grip through the servos).
      bottle_squeeze: the same for bottles, the heaviest class (up to 0.8 kg, twice the others' top mass):
        on the 21 bottle runs of seed 4242, 1.8 cm held 19 executed grasps against 17 at 1.2 cm, and more
        of the chosen grasps held every hypothesis (the slips were heavy bottles sliding out of a pinch).
      min_squeeze: a closing fingertip that stops short of its target along the grasp axis counts as on
        target while it still ends this far inside the surface (the IK error then counts only the rest).
      open_offset: pre-shape fingertip targets lie this far outside the surface (the widest opening tried).
      open_min, open_levels: narrower pre-shape openings tried too (``open_levels`` offsets evenly from
        ``open_offset`` down to ``open_min``); each candidate keeps the widest one its IK reaches. Wide objects
        (a bowl across its rim, 12-15 cm) leave no room for a 25 mm opening within the hand's span.
      table_clearance: hand joint points must stay this far above the table (plus their capsule radius).
      top, side: generate top / side approaches.
      preshapes: subset of :data:`PRESHAPES`.
      yaw_samples: grasp-axis directions for round objects (top) and approach azimuths (side).
      top_depth: how far below the object's top the top-approach contacts lie (fraction of its height,
        clipped to ``top_depth_max``).
      top_depth_max: m.
      rim_pinch: kinds whose top approaches include rim pinches (thumb inside the hollow wall, fingers
        outside); a bowl's top approaches are rim pinches only (it is too wide to grasp across), a cup's
        are grasps across the rim, plus rim pinches when "cup" is listed. Not by default: on three cups alone
        (7-10 cm, 0.15-0.35 kg; MuJoCo C) 1 of 18 IK-feasible rim pinches held against 30 of 36 grasps
        across the rim, and deeper finger contacts (45-60 mm) left no rim pinch IK-feasible.
      rim_thumb_depth, rim_finger_depth: in a rim pinch, the thumb's / fingers' contacts lie this far below
        the rim (m; clipped to 0.4 / 0.75 of the vessel's height).
      wrap_angle: radians; the side power grasps of the kinds in ``wrap_kinds`` wrap the body: their closing
        contacts lie this far around it past the widest chord (toward the far side, thumb and fingers alike),
        the palm against the body (stand-offs ``wrap_standoff_grid``); the pre-shape still opens across the
        widest chord, so the hand clears the body on its way in. 0: plain power grasps (contacts on the widest
        chord, the palm ``standoff_grid`` off the body). Why bottles (the heaviest class, up to 0.8 kg): on the
        53 bottle runs of seeds 6868 and 7979 (pipeline_eval, everything else equal) the wrap held 53 executed
        grasps against 50 with plain power grasps, and the validation chose a power grasp in 47 runs against 38
        (``experiments/results/pipeline/pipeline.md``).
      wrap_kinds: kinds whose side power grasps wrap (of "cup", "can", "bottle").
      wrap_standoff_grid: palm stand-offs of the wrapping grasps, one per ``standoff_grid`` entry (the
        placement grid keeps one shape for every candidate).
      side_height: contact height of side approaches as a fraction of the object height above its bottom.
      bottle_side_height: the same for bottles (clipped to 2 cm below the shoulder): near the body's centre
        of mass, so a grip that slips turns the bottle less and a brushing approach tips it less.
      distal_grid, lateral_grid, standoff_grid: placement grid: distal / lateral position of the grasp centre
        in the hand frame and the palm's stand-off (gap to the object along the approach).
      ik_tol, ik_iters, ik_seeds: ``jaxhand.kinematics.ik.solve`` settings.
      max_ik_error: candidates whose best placement misses a target by more are marked infeasible.
      table_z: m.
    """

    squeeze: float = 0.012
    bottle_squeeze: float = 0.018
    min_squeeze: float = 0.004
    open_offset: float = 0.025
    open_min: float = 0.010
    open_levels: int = 3
    table_clearance: float = 0.006
    top: bool = True
    side: bool = True
    preshapes: tuple = PRESHAPES
    yaw_samples: int = 8
    top_depth: float = 0.5
    top_depth_max: float = 0.035
    rim_pinch: tuple = ("bowl",)
    rim_thumb_depth: float = 0.012
    rim_finger_depth: float = 0.03
    wrap_angle: float = 1.0
    wrap_kinds: tuple = ("bottle",)
    wrap_standoff_grid: tuple = (0.0, 0.005, 0.01)
    side_height: float = 0.55
    bottle_side_height: float = 0.4
    distal_grid: tuple = (0.055, 0.07, 0.085, 0.10)
    lateral_grid: tuple = (-0.02, 0.0, 0.02)
    standoff_grid: tuple = (0.01, 0.03, 0.05)
    ik_tol: float = 1e-3
    ik_iters: int = 30
    ik_seeds: int = 8
    max_ik_error: float = 0.004
    table_z: float = 0.0

    def __post_init__(self):
        for name in ("squeeze", "bottle_squeeze", "min_squeeze", "open_offset", "open_min", "table_clearance", "top_depth_max", "ik_tol", "max_ik_error"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not set(self.preshapes) <= set(PRESHAPES) or not self.preshapes:
            raise ValueError(f"preshapes must be a non-empty subset of {PRESHAPES}, got {self.preshapes!r}")
        if not set(self.rim_pinch) <= {"bowl", "cup"}:
            raise ValueError(f"rim_pinch must be a subset of ('bowl', 'cup'), got {self.rim_pinch!r}")
        if not (self.top or self.side):
            raise ValueError("enable top and/or side approaches")
        if self.open_min > self.open_offset or int(self.open_levels) < 1:
            raise ValueError(f"need open_min <= open_offset and open_levels >= 1, got {self.open_min}, "
                             f"{self.open_offset}, {self.open_levels}")
        if self.yaw_samples < 1 or self.ik_iters < 1 or self.ik_seeds < 1:
            raise ValueError("yaw_samples, ik_iters and ik_seeds must be >= 1")
        for name in ("distal_grid", "lateral_grid", "standoff_grid"):
            if len(getattr(self, name)) < 1:
                raise ValueError(f"{name} must not be empty")
        if not (math.isfinite(self.wrap_angle) and 0.0 <= self.wrap_angle < math.pi / 2):
            raise ValueError(f"wrap_angle must lie in [0, pi/2) radians, got {self.wrap_angle!r}")
        if not set(self.wrap_kinds) <= {"cup", "can", "bottle"}:
            raise ValueError(f"wrap_kinds must be a subset of ('cup', 'can', 'bottle'), got {self.wrap_kinds!r}")
        if len(self.wrap_standoff_grid) != len(self.standoff_grid):
            raise ValueError(f"wrap_standoff_grid needs one entry per standoff_grid entry "
                             f"({len(self.standoff_grid)}), got {self.wrap_standoff_grid!r}")


    @property
    def open_offsets(self) -> tuple:
        """The pre-shape openings tried (metres, widest first)."""
        if self.open_levels == 1:
            return (float(self.open_offset),)
        return tuple(float(v) for v in np.linspace(self.open_offset, self.open_min, int(self.open_levels)))


def default_config() -> GraspConfig:
    """The documented defaults of :class:`GraspConfig`."""
    return GraspConfig()


@dataclasses.dataclass(frozen=True)
class GraspFrames:
    """Grasp frames of N candidates (NumPy float64 / object arrays): centre [N, 3], axis [N, 3], approach
    [N, 3], half widths of the thumb / finger side at the finger lateral offsets ``half_t [N]``,
    ``half_f [N, 4]`` (metres; NaN where that finger misses the object), ``extent [N]`` (object extent from
    the centre toward the palm along -approach), ``preshape [N]`` (str), ``approach_kind [N]`` ("top"/"side"),
    ``finger_drop [N]`` (metres the finger contacts lie deeper along the approach than the thumb's; 0 except
    in a rim pinch), ``wrap [N]`` (radians the closing contacts lie around the body past the widest chord; 0
    except in a wrapping side grasp)."""

    centre: np.ndarray
    axis: np.ndarray
    approach: np.ndarray
    half_t: np.ndarray
    half_f: np.ndarray
    extent: np.ndarray
    preshape: np.ndarray
    approach_kind: np.ndarray
    finger_drop: np.ndarray
    wrap: np.ndarray


@dataclasses.dataclass(frozen=True)
class GraspPlan:
    """Planned candidates.

    Attributes:
      candidates: :class:`jaxhand.sim.GraspCandidates` ``[N]``.
      feasible: ``[N]`` bool, IK reached both target sets within ``max_ik_error`` and the hand clears the table.
      ik_error: ``[N]`` metres, the larger of the pre-shape / closing IK errors of the chosen placement (the
        closing one with the axial slack of :attr:`GraspConfig.min_squeeze`).
      preshape, approach_kind: ``[N]`` str arrays.
      fingertip_targets: ``[N, 5, 3]`` closing fingertip targets in the world (NaN for unused fingers).
      open_offset: ``[N]`` metres, the pre-shape opening chosen (see :attr:`GraspConfig.open_offsets`);
        None for plans built without it.
      table_clear: ``[N]`` bool, the chosen placement keeps the hand ``table_clearance`` above the table at the
        pre-shape and closing poses (whatever the IK error); None for plans built without it.
      wrap: ``[N]`` radians, the wrap angle of a wrapping side grasp (0 for every other candidate;
        :attr:`GraspConfig.wrap_angle`); None for plans built without it.
    """

    candidates: GraspCandidates
    feasible: np.ndarray
    ik_error: np.ndarray
    preshape: np.ndarray
    approach_kind: np.ndarray
    fingertip_targets: np.ndarray
    open_offset: np.ndarray | None = None
    table_clear: np.ndarray | None = None
    wrap: np.ndarray | None = None

    def select(self, mask) -> "GraspPlan":
        """The plan restricted to ``mask`` (bool [N]) or integer indices."""
        idx = np.flatnonzero(mask) if np.asarray(mask).dtype == bool else np.asarray(mask)
        return GraspPlan(self.candidates[idx], self.feasible[idx], self.ik_error[idx], self.preshape[idx],
                         self.approach_kind[idx], self.fingertip_targets[idx],
                         None if self.open_offset is None else self.open_offset[idx],
                         None if self.table_clear is None else self.table_clear[idx],
                         None if self.wrap is None else self.wrap[idx])


def rotation_quat(R) -> np.ndarray:
    """``[..., 3, 3]`` rotation matrices -> ``[..., 4]`` unit quaternions (w, x, y, z), float64 NumPy."""
    R = np.asarray(R, np.float64)
    flat = R.reshape(-1, 3, 3)
    return np.stack([_mjcf._quat(r) for r in flat]).reshape(R.shape[:-2] + (4,))


def _half_width(spec, z_local, lateral):
    """Distance from the object's vertical axis to its collision surface at body height ``z_local`` along a
    horizontal direction, for a chord at ``lateral`` offset (both broadcast); NaN where the chord misses or the
    height lies within 4 mm of the object's top or bottom (or beyond). Boxes: along a face normal (yaw-aligned
    axes only)."""
    from jaxhand.world.objects import object_half_height

    p = spec.params
    lateral = np.asarray(lateral, np.float64)
    z_local = np.asarray(z_local, np.float64)
    on_body = np.abs(z_local) < object_half_height(spec) - 0.004
    if spec.kind == "cube":
        e = p["edge"] / 2
        return np.where((np.abs(lateral) < e - 0.004) & on_body, e, np.nan)
    if spec.kind == "ball":
        r2 = p["radius"] ** 2 - z_local ** 2 - lateral ** 2
        return np.where(r2 > (0.004) ** 2, np.sqrt(np.maximum(r2, 0)), np.nan)
    if spec.kind in ("cup", "bowl"):   # the collision wall's outer profile (jaxhand.world.objects), piecewise linear
        from jaxhand.world.objects import vessel_collision_profile

        prof = vessel_collision_profile(spec.kind, p)
        r = np.interp(z_local, prof[:, 1], prof[:, 0])
    elif spec.kind == "can":
        r = np.full_like(z_local, p["radius"])
    else:  # bottle: the collision hull's body and shoulder (jaxhand.world.objects), the neck above
        from jaxhand.world.objects import bottle_collision_profile

        prof = bottle_collision_profile(p)
        r = np.interp(z_local, prof[:, 1], prof[:, 0])
    r2 = r ** 2 - lateral ** 2
    return np.where((r2 > (0.004) ** 2) & on_body, np.sqrt(np.maximum(r2, 0)), np.nan)


def grasp_frames(spec, pos, yaw: float = 0.0, config: GraspConfig | None = None) -> GraspFrames:
    """Grasp frames (module docstring) for an upright object at ``pos`` (world, body origin) with ``yaw``.

    Raises:
      ValueError: non-finite pose.
    """
    cfg = default_config() if config is None else config
    pos = np.asarray(pos, np.float64)
    if pos.shape != (3,) or not np.all(np.isfinite(pos)) or not math.isfinite(yaw):
        raise ValueError(f"pos must be 3 finite numbers and yaw finite, got {pos!r}, {yaw!r}")
    half_h = float(_mjcf_half_height(spec))
    height = 2 * half_h
    rows = []
    kind = spec.kind
    if kind == "cube":
        top_yaws = yaw + np.arange(4) * (np.pi / 2)
        side_az = yaw + np.arange(4) * (np.pi / 2)
    else:
        top_yaws = yaw + np.arange(cfg.yaw_samples) * (2 * np.pi / cfg.yaw_samples)
        side_az = yaw + np.arange(cfg.yaw_samples) * (2 * np.pi / cfg.yaw_samples)
    ez = np.array([0.0, 0.0, 1.0])
    if cfg.top and kind in cfg.rim_pinch:
        rows.extend(_rim_rows(spec, pos, top_yaws, cfg))
    if cfg.top and kind != "bowl":    # a bowl (12-15 cm) is too wide to grasp across its rim
        if kind == "bottle":
            depth = 0.5 * spec.params["neck_length"]
        else:
            depth = min(cfg.top_depth * height, cfg.top_depth_max)
        z_local = half_h - depth
        for th in top_yaws:
            g = np.array([math.cos(th), math.sin(th), 0.0])
            for ps in cfg.preshapes:
                rows.append(_Row(pos + z_local * ez, g, -ez, z_local, depth, ps, "top"))
    if cfg.side and kind in ("cube", "cup", "can", "bottle"):
        z_local = -half_h + cfg.side_height * height
        if kind == "bottle":   # the body, below the shoulder, near its centre of mass
            z_local = min(-half_h + cfg.bottle_side_height * height,
                          half_h - spec.params["neck_length"] - spec.params["shoulder_length"] - 0.02)
        for th in side_az:
            a = np.array([math.cos(th), math.sin(th), 0.0])       # toward the object axis
            for sgn in (1.0, -1.0):
                g = sgn * np.cross(ez, a)
                ext = float(_half_width(spec, z_local, 0.0))
                for ps in cfg.preshapes:
                    wrap = float(cfg.wrap_angle) if ps == "power" and kind in cfg.wrap_kinds else 0.0
                    rows.append(_Row(pos + z_local * ez, g, a, z_local, ext, ps, "side", wrap=wrap, vertical=sgn))
    centre = np.stack([r.centre for r in rows])
    axis = np.stack([r.axis for r in rows])
    approach = np.stack([r.approach for r in rows])
    # rim rows carry their own contact distances (thumb inside the wall, fingers outside and lower)
    half_t = np.array([r.half_t if r.half_t is not None else float(_half_width(spec, r.z_local, 0.0))
                       for r in rows])
    half_f = np.stack([r.half_f if r.half_f is not None else _finger_half_widths(spec, r) for r in rows])
    return GraspFrames(centre=centre, axis=axis, approach=approach, half_t=half_t, half_f=half_f,
                       extent=np.array([r.extent for r in rows]), preshape=np.array([r.preshape for r in rows]),
                       approach_kind=np.array([r.kind for r in rows]),
                       finger_drop=np.array([r.drop for r in rows]), wrap=np.array([r.wrap for r in rows]))


class _Row(NamedTuple):
    """One candidate's frame while :func:`grasp_frames` collects them; ``half_t`` / ``half_f`` None: the
    contact distances follow from the object's surface at ``z_local`` (every row but a bowl's rim pinch);
    ``vertical``: +-1 in a side grasp (the fingers' lateral offsets run along world +-z), 0 otherwise."""

    centre: np.ndarray
    axis: np.ndarray
    approach: np.ndarray
    z_local: float
    extent: float
    preshape: str
    kind: str
    half_t: float | None = None
    half_f: np.ndarray | None = None
    drop: float = 0.0
    wrap: float = 0.0
    vertical: float = 0.0


def _finger_half_widths(spec, row: _Row) -> np.ndarray:
    """[4] surface distances from the axis at the fingers' lateral offsets (hand y). In a side grasp the hand
    y runs along world ``row.vertical * z`` (``R = [g, a x g, a]`` with ``g = +-z x a``), so the fingers sit at
    other heights on the widest chord; in a top grasp it is horizontal, so they sit on parallel chords."""
    lat = np.asarray(_LATERAL[row.preshape], np.float64)
    if row.vertical:
        return _half_width(spec, row.z_local + row.vertical * lat, 0.0)
    return _half_width(spec, row.z_local, lat)


def _rim_rows(spec, pos, azimuths, cfg: GraspConfig) -> list:
    """Rim pinches of a hollow vessel (bowl or cup; top approach): per azimuth, the grasp axis points
    radially out, the thumb presses on the inside of the wall ``rim_thumb_depth`` below the rim and the
    fingers on the outside ``rim_finger_depth`` below it. The vessel hangs inward of the grip, and its weight
    turns it about the rim's tangent; the thumb high inside and the fingers low outside make the opposing
    couple (normal force times their height difference), as in a human's one-handed bowl or mug pick-up.

    The grasp centre lies in the wall at the thumb's height; ``half_t`` is the distance to the inner surface
    (along -axis), ``half_f`` to the outer surface at each finger's lateral offset and the fingers' height
    (along +axis; the wall narrows downward, so it may be negative), ``drop`` how much deeper along the
    approach the fingers' contacts lie."""
    from jaxhand.world.objects import VESSEL_WALL, object_half_height, vessel_collision_profile

    p = spec.params
    prof = vessel_collision_profile(spec.kind, p)
    R = lambda z: float(np.interp(z, prof[:, 1], prof[:, 0]))     # outer radius at body height z
    t = min(VESSEL_WALL, 0.5 * p["radius_bottom"])
    half_h = object_half_height(spec)
    h = 2 * half_h
    d_t = min(cfg.rim_thumb_depth, 0.4 * h)
    d_f = min(cfg.rim_finger_depth, 0.75 * h)
    z_t, z_f = half_h - d_t, half_h - d_f
    r_c = R(z_t) - 0.5 * t                                         # mid-wall at the thumb's height
    r_f = R(z_f)                                                   # outer radius at the fingers' height
    ez = np.array([0.0, 0.0, 1.0])
    extras = {}
    for ps in cfg.preshapes:   # the contact distances depend on the pre-shape only, not on the azimuth
        lat = np.asarray(_LATERAL[ps], np.float64)
        half_f = np.where(np.abs(lat) < r_f - 0.004, np.sqrt(np.maximum(r_f ** 2 - lat ** 2, 0.0)) - r_c, np.nan)
        extras[ps] = {"half_t": r_c - (R(z_t) - t), "half_f": half_f, "drop": d_f - d_t}
    rows = []
    for th in azimuths:
        g = np.array([math.cos(th), math.sin(th), 0.0])
        for ps in cfg.preshapes:
            rows.append(_Row(pos + z_t * ez + r_c * g, g, -ez, z_t, d_t, ps, "top", **extras[ps]))
    return rows


def _mjcf_half_height(spec):
    from jaxhand.world.objects import object_half_height

    return object_half_height(spec)


def _placements(fr: GraspFrames, cfg: GraspConfig, face_z: float) -> np.ndarray:
    """``[N, G, 3]`` grasp centres in the hand frame (distal, lateral, normal), per candidate and placement of
    the grid (distal x lateral x stand-off, a wrapping grasp with its own stand-off), the normal offset from the
    palm's volar face ``face_z``."""
    grid = np.array([(d, l, s, sw) for d in cfg.distal_grid for l in cfg.lateral_grid
                     for s, sw in zip(cfg.standoff_grid, cfg.wrap_standoff_grid)])
    wrap = np.asarray(fr.wrap, np.float64)
    c_h = np.zeros((fr.centre.shape[0], grid.shape[0], 3))
    c_h[..., 0] = grid[None, :, 0]
    c_h[..., 1] = grid[None, :, 1]
    c_h[..., 2] = face_z + fr.extent[:, None] + np.where((wrap > 0)[:, None], grid[None, :, 3], grid[None, :, 2])
    return c_h


def _closing_error(hand, qc, t_close, u_close, used, squeeze: float, cfg: GraspConfig) -> np.ndarray:
    """``[N, G]`` IK error (metres) of the closing joint values ``qc [N, G, 21]`` against the closing targets
    ``t_close [N, G, 5, 3]`` (pressing directions ``u_close [N, 5, 3]``; unused fingers ``used [N, 5]`` skipped).

    Closing targets lie ``squeeze`` inside the surface only to set the grip through the servos: a tip that stops
    short along its pressing direction (the surface normal) still presses as long as it ends ``min_squeeze``
    inside. So the error counts that miss only beyond the slack (and the rest in full)."""
    N, G = qc.shape[:2]
    tips_c = np.asarray(hand.fingertips(jnp.asarray(qc.reshape(-1, 21), jnp.float32)), np.float64)
    d_c = tips_c.reshape(N, G, 5, 3) - t_close
    ax = np.einsum("ngfk,nfk->ngf", d_c, u_close)
    perp = np.linalg.norm(d_c - ax[..., None] * u_close[:, None], axis=-1)
    slack = max(squeeze - cfg.min_squeeze, 0.0)
    e_f = np.sqrt(perp ** 2 + np.maximum(np.abs(ax) - slack, 0.0) ** 2)
    return np.max(np.where(used[:, None, :], e_f, 0.0), -1)


def _openings(hand, q_all, e_all, err_c, R, p_base, cfg: GraspConfig):
    """The pre-shape opening of each placement: the widest one that IK reaches and that keeps the hand above
    the table (else the one with the smallest error and table violation).

    Args: ``q_all [1 + L, N, G, 21]`` / ``e_all [1 + L, N, G]`` the joint values and IK errors of the closing
    targets (row 0) and the L openings, ``err_c [N, G]`` the closing error, ``R [N, 3, 3]`` and ``p_base [N, G,
    3]`` the wrist orientations and positions.

    Returns: ``(level [N, G], pre-shape q [N, G, 21], IK error [N, G] (the worse of closing and opening),
    table violation [N, G] metres, good [N, G])``."""
    L1, N, G = e_all.shape
    # lowest hand point (joint points minus radius, palm capsules) at the closing pose and each pre-shape
    low_all = _lowest(hand, q_all.reshape(L1 * N, G, 21), np.tile(R, (L1, 1, 1)),
                      np.tile(p_base, (L1, 1, 1))).reshape(L1, N, G)
    tv_all = np.maximum(cfg.table_z + cfg.table_clearance - low_all, 0.0)
    ok_p = (e_all[1:] <= cfg.max_ik_error) & (tv_all[1:] <= 1e-9)                     # [L, N, G]
    lvl = np.where(ok_p.any(0), np.argmax(ok_p, 0), np.argmin(e_all[1:] + 10.0 * tv_all[1:], 0))
    ng = np.ix_(np.arange(N), np.arange(G))
    err = np.maximum(err_c, e_all[1:][(lvl,) + ng])
    table_violation = np.maximum(tv_all[0], tv_all[1:][(lvl,) + ng])
    good = (err <= cfg.max_ik_error) & (table_violation <= 1e-9)
    return lvl, q_all[1:][(lvl,) + ng], err, table_violation, good


def plan_grasps(hand, spec, pos, yaw: float = 0.0, config: GraspConfig | None = None, *,
                key=None) -> GraspPlan:
    """Grasp candidates with IK-solved pre-shape and closing targets (module docstring).

    Args:
      hand: ``HandModel`` (``paper_hand(side)``, identity mount). A left hand is planned as the mirror image
        of the right one: the right hand's plan for the object mirrored through the world x-z plane, mirrored
        back (same joint targets; wrist ``R -> M R M``, positions ``p -> M p``, ``M = diag(1, -1, 1)``).
        Every object class is symmetric about its own x-z plane (a cup's handle points along +x), so the
        mirrored object is the same object at ``(x, -y, z)``, yaw ``-yaw``.
      spec: ``jaxhand.world.objects.ObjectSpec``.
      pos: ``[3]`` object body origin in the world (metres); yaw: radians about +z.
      config: :class:`GraspConfig`. key: PRNG key for the IK seeds (default ``PRNGKey(0)``).

    Returns:
      :class:`GraspPlan` with ``N`` candidates (all of them; ``feasible`` marks the usable ones).

    Raises:
      ValueError: bad pose or config.
    """
    from jaxhand.kinematics import ik as _ik

    cfg = default_config() if config is None else config
    key = jax.random.PRNGKey(0) if key is None else key
    if getattr(hand, "side", "right") == "left":
        return _mirrored_plan(hand, spec, pos, yaw, cfg, key)
    fr = grasp_frames(spec, pos, yaw, cfg)
    N = fr.centre.shape[0]
    palm = _mjcf.palm_frame(hand)
    face_z = float(palm["centre"][2])                      # palm's volar face (hand z) at q = 0
    R = np.stack([fr.axis, np.cross(fr.approach, fr.axis), fr.approach], axis=-1)      # [N, 3, 3] world<-hand
    used = np.array([_USED[p] for p in fr.preshape])                                   # [N, 5]
    lat = np.array([_LATERAL[p] for p in fr.preshape])                                 # [N, 4]
    half_f = np.where(used[:, 1:], fr.half_f, 0.0)
    used = used & np.concatenate([np.ones((N, 1), bool), np.isfinite(half_f)], 1)
    half_f = np.nan_to_num(half_f)
    half_t = np.nan_to_num(fr.half_t)
    drop = np.asarray(fr.finger_drop, np.float64)
    wrap = np.asarray(fr.wrap, np.float64)
    c_h = _placements(fr, cfg, face_z)                                               # [N, G, 3]
    G = c_h.shape[1]

    def directions(angle):
        """[N, 5, 3] unit directions (hand frame) from the object's axis to each contact: across the widest
        chord (-x for the thumb, +x for the fingers), turned by ``angle [N]`` toward the far side (+z)."""
        u = np.zeros((N, 5, 3))
        u[:, :, 0] = np.cos(angle)[:, None] * np.array([-1.0, 1, 1, 1, 1])
        u[:, :, 2] = np.sin(angle)[:, None]
        return u

    def targets(offset, wrapped=True):
        """[N, G, 5, 3] fingertip targets ``offset`` outside the surface (inside for < 0) and their
        directions; the pre-shape (``wrapped=False``) opens across the widest chord whatever the wrap, so it
        clears the body."""
        u = directions(wrap if wrapped else np.zeros(N))
        dist = np.concatenate([half_t[:, None], half_f], 1) + offset                    # [N, 5]
        t = c_h[:, :, None, :] + (dist[..., None] * u)[:, None]
        t[..., 1:, 1] += lat[:, None, :]
        t[..., 1:, 2] += drop[:, None, None]
        return t, u

    # One IK call for the closing targets and every pre-shape opening (widest first): the pre-shape only has
    # to clear the object, so a candidate whose widest opening is out of the hand's span (a bowl's rim, a
    # cup's mouth) falls back to a narrower one instead of being dropped.
    opens = cfg.open_offsets
    L = len(opens)
    squeeze = cfg.bottle_squeeze if spec.kind == "bottle" else cfg.squeeze
    t_close, u_close = targets(-squeeze)
    t_all = np.stack([t_close] + [targets(o, wrapped=False)[0] for o in opens], 0)   # [1 + L, N, G, 5, 3]
    mask = np.broadcast_to(used[None, :, None, :], (1 + L, N, G, 5)).reshape(-1, 5)
    sol = _ik.solve(hand, jnp.asarray(t_all.reshape(-1, 5, 3), jnp.float32), key, fingers=mask, wrist_target=0.0,
                    num_seeds=cfg.ik_seeds, max_iters=cfg.ik_iters, tol=cfg.ik_tol)
    q_all = np.asarray(sol.q, np.float64).reshape(1 + L, N, G, 21)
    e_all = np.asarray(sol.error, np.float64).reshape(1 + L, N, G)
    qc = q_all[0]
    err_c = _closing_error(hand, qc, t_close, u_close, used, squeeze, cfg)
    # wrist base position in the world for each placement: centre - R c_h
    p_base = fr.centre[:, None, :] - np.einsum("nij,ngj->ngi", R, c_h)
    lvl, qp, err, table_violation, good = _openings(hand, q_all, e_all, err_c, R, p_base, cfg)
    # feasible placements first, then the wider opening, then the smaller IK error
    score = np.where(good, 0.0, 1.0) + err + 10.0 * table_violation + 1e-3 * lvl
    best = np.argmin(score, axis=1)
    ar = np.arange(N)
    q_close, q_pre = qc[ar, best], qp[ar, best]
    feasible = good[ar, best] & used[:, 0]
    wrist_pos = p_base[ar, best]
    tips_world = np.einsum("nij,nfj->nfi", R, t_close[ar, best]) + wrist_pos[:, None, :]
    tips_world = np.where(used[..., None], tips_world, np.nan)
    cands = GraspCandidates(
        wrist_pos=jnp.asarray(wrist_pos, jnp.float32),
        wrist_quat=jnp.asarray(rotation_quat(R), jnp.float32),
        approach=jnp.asarray(fr.approach, jnp.float32),
        q_pre=jnp.asarray(q_pre, jnp.float32),
        q_close=jnp.asarray(q_close, jnp.float32))
    return GraspPlan(candidates=cands, feasible=feasible, ik_error=err[ar, best], preshape=fr.preshape,
                     approach_kind=fr.approach_kind, fingertip_targets=tips_world,
                     open_offset=np.asarray(opens, np.float64)[lvl[ar, best]],
                     table_clear=table_violation[ar, best] <= 1e-9, wrap=wrap)


_MIRROR = np.diag([1.0, -1.0, 1.0])


def _mirrored_quat(q) -> np.ndarray:
    """``[..., 4]`` quaternions (w, x, y, z) of rotations ``R`` -> those of ``M R M``, ``M = diag(1, -1, 1)``
    (the reflection through the x-z plane; ``M R M`` is the conjugation of ``R`` by the half turn about y, so
    the quaternion becomes ``(w, -x, y, -z)``), float64."""
    return np.asarray(q, np.float64) * np.array([1.0, -1.0, 1.0, -1.0])


def is_mirror_image(left, right) -> bool:
    """Whether ``left``'s fingertips are ``right``'s reflected through the base x-z plane at the same joint
    values (checked by FK at 4 fixed random poses within the limits, 10 um)."""
    q = jnp.asarray(np.random.default_rng(0).uniform(np.asarray(right.lower), np.asarray(right.upper), (4, 21)),
                    jnp.float32)
    want = np.einsum("ij,nfj->nfi", _MIRROR, np.asarray(right.fingertips(q), np.float64))
    return bool(np.allclose(np.asarray(left.fingertips(q), np.float64), want, atol=1e-5))


def _mirrored_plan(hand, spec, pos, yaw, cfg, key) -> GraspPlan:
    """A left hand's plan: the right twin's plan on the mirrored object, mirrored back (see plan_grasps)."""
    from jaxhand.kinematics.hand import paper_hand

    twin = paper_hand("right", hand_length=hand.hand_length)
    if not is_mirror_image(hand, twin):
        raise ValueError("plan_grasps plans a left hand as the mirror image of paper_hand('right'); this left "
                         "hand is not that mirror image (other segments or limits, or a non-identity mount)")
    pos = np.asarray(pos, np.float64)
    p = plan_grasps(twin, spec, _MIRROR @ pos, -float(yaw), cfg, key=key)
    c = p.candidates
    flip = lambda v: jnp.asarray(np.asarray(v, np.float64) @ _MIRROR, jnp.float32)  # noqa: E731  (W v, rows)
    quat = jnp.asarray(_mirrored_quat(c.wrist_quat), jnp.float32)
    cands = GraspCandidates(wrist_pos=flip(c.wrist_pos), wrist_quat=quat, approach=flip(c.approach),
                            q_pre=c.q_pre, q_close=c.q_close)
    return dataclasses.replace(p, candidates=cands, fingertip_targets=p.fingertip_targets @ _MIRROR)


def _lowest(hand, q, R, p_base):
    """[N, G] lowest world z of the hand's finger and palm capsule end points (minus their radii)."""
    cfg = _mjcf.default_config()
    fk = hand.fk(jnp.asarray(q, jnp.float32))
    pts = np.asarray(fk.frames, np.float64)[..., 1:, :3, 3]                      # [N, G, 20, 3]
    radii = []
    for f in range(5):
        r1, r2, r3 = cfg.thumb_radius if f == 0 else cfg.finger_radius
        radii.append([r1, max(r1, r2), max(r2, r3), r3])
    radii = np.asarray(radii).reshape(-1)
    z = np.einsum("nj,ngkj->ngk", R[:, 2, :], pts) + p_base[..., None, 2] - radii
    pts_palm, r_palm = _mjcf.palm_points(hand, cfg)
    palm = np.asarray(fk.palm, np.float64)
    pc = np.einsum("ngij,kj->ngki", palm[..., :3, :3], pts_palm) + palm[..., None, :3, 3]
    zc = np.einsum("nj,ngkj->ngk", R[:, 2, :], pc) + p_base[..., None, 2] - r_palm
    return np.minimum(z.min(-1), zc.min(-1))
