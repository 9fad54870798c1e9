"""Batched grasp validation of the D-H hand on one object: MJX (``jit(vmap(scan(mjx.step)))``) and MuJoCo's C
engine (``mujoco.rollout``, multi-threaded) on the same candidates, controls and steps.

The validation model (:func:`validation_xml`) is the hand on its actuated arm mount (``jaxhand.world.mjcf``), ONE
object (``jaxhand.world.objects.object_body_xml``) resting on a table plane at ``z = table_z``, and three force
motors on the object's free joint (world x, y, z) that apply the disturbance. Contacts are pruned through
contype/conaffinity to hand-object and object-table pairs only (hand geoms: contype 1, conaffinity 0; object:
contype 2, conaffinity 1|4; table: contype 4, conaffinity 0; optional neighbours collide with hand, object
and table, optional static boxes with the hand only); MJX pays for every candidate pair every step,
MuJoCo C only for the pairs its broad phase finds, so pruning is what lets MJX win.

Per candidate (:class:`GraspCandidates`: wrist pose = hand base frame pose in the world, approach direction,
pre-shape ``q_pre`` and closing targets ``q_close``), the controls follow one schedule computed in-graph from the
step index (:meth:`GraspValidator.controls`), identically for both engines:

  approach  ``approach_steps``: the mount moves from ``wrist_pos - approach_distance * approach`` to
            ``wrist_pos`` (smoothstep), fingers held at ``q_pre``;
  close     ``close_steps``: finger targets go from ``q_pre`` to ``q_close`` (smoothstep);
  lift      ``lift_steps``: the mount rises ``lift_height`` along world +z (smoothstep);
  hold      ``hold_steps``: nothing changes;
  disturb   6 x ``disturb_steps``: a force of ``disturb_accel * object mass`` newtons on the object along
            +x, -x, +y, -y, +z, -z (world), one direction after the other (the DexGraspNet / BODex test of
            holding against gravity in six directions, here on top of real gravity).

Verdict (:meth:`GraspValidator.evaluate`, the same JAX code for both engines) from the state at three
checkpoints: ``close`` (after approach + close), ``hold`` (after the hold, before the disturbance) and ``end``
(after ``T - 1`` steps, ``T`` the total): with ``p`` the object position and ``rel = R_hand^T (p - p_hand)`` the
object in the hand base frame,

  lifted       ``p_z(end) - p_z(initial) >= min_lift``;
  held         ``|rel(end) - rel(hold)| <= max_displacement`` (the disturbance did not move it in the hand);
  penetration  max over checkpoints of the deepest hand-object contact ``<= max_penetration``;
  table        the lowest point of the hand (finger and palm capsule end caps, from the D-H FK of the
               recorded joint values) at ``close`` and ``hold`` is no deeper than ``max_table_penetration``
               below the table (hand-table contacts are pruned, so this is checked instead of simulated);
  stable       every recorded value finite, every ``|qvel|`` over the whole run ``<= max_speed``, and (C
               engine) no automatic reset by MuJoCo's instability check; candidates with non-finite inputs
               are simulated from a safe stand-in state and reported ``invalid``;

``success = lifted & held & penetration & table & stable & ~invalid``. Nothing raises for a bad or unstable
candidate; shape / type errors of the inputs raise at the boundary. Reported beside the verdict, not part of it:
what the grasp did to the obstacles (``neighbour_shift``: the largest displacement on the table plane from its
start, ``neighbour_tilt``: the largest lean of an obstacle's vertical axis, both at ``end``).

Two hands (``GraspValidator((right, left), ...)``, :class:`BimanualCandidates`): both hands on their own mounts in
one model (names prefixed ``right_`` / ``left_``; qpos: right mount 6 + hand 21, left mount 6 + hand 21, object 7,
obstacles; ctrl: right 28, left 28, disturbance 3), on the same schedule; the left hand's geoms carry contype 32,
so the two hands collide with each other and never with themselves. Verdict as above with ``held`` taken in both
hands' frames (the larger displacement), ``penetration`` the deepest of either hand's contacts and ``table`` over
both hands. Used for the two-palm clamps of :mod:`jaxhand.planning.bimanual` (the seed's Figure 9 b).

Checkpoint ``i`` means "the state after ``i`` steps": MJX reads the qpos before scan iteration ``i`` and the
contacts that iteration's ``mjx.step`` computes at that state; the C engine reads rollout state row ``i - 1``
and the contact sensor of row ``i`` (computed during step ``i + 1`` at the same state).

Penetration: MJX reads ``Data``'s contact array (hand-object pairs); the C model carries one extra
``<contact subtree1=mount body2=object data="found dist" reduce="mindist">`` sensor (MJX has no subtree contact
sensor, so only the C variant of the XML has it; sensors do not change the dynamics).
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import sys
from typing import Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxhand.sim import cpu_cholesky as _cpu_cholesky
from jaxhand.planning.candidates import BimanualCandidates, GraspCandidates
from jaxhand.world import mjcf as _mjcf

# MJX's batched Choleskys on the CPU: a loop of single-matrix LAPACK calls, not jaxlib 0.10's pool fan-out,
# which deadlocked a 2-core machine's validation (jaxhand.sim.cpu_cholesky)
_cpu_cholesky.install()

__all__ = ["ValidationConfig", "default_config", "fast_config", "ValidationResult", "GraspValidator",
           "validation_xml", "agreement"]

_DIRS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float32)
HAND_CONTYPE, HAND_CONAFFINITY = 1, 0
# the second hand of a two-hand model: its own bit, so that the two hands collide with each other (neither
# collides with itself) and with everything the first hand collides with
SECOND_HAND_CONTYPE, SECOND_HAND_CONAFFINITY = 32, 1
OBJECT_CONTYPE, OBJECT_CONAFFINITY = 2, 1 | 4 | 32
TABLE_CONTYPE, TABLE_CONAFFINITY = 4, 0
OBSTACLE_CONTYPE, OBSTACLE_CONAFFINITY = 8, 1 | 2 | 4 | 32
# static boxes stop the hand only: a world-fixed box the object touched would be a wall it cannot push away, and
# grasps that held only because the object leaned on such a wall failed on the real (movable) neighbour
STATIC_CONTYPE, STATIC_CONAFFINITY = 16, 1 | 32
HAND_PREFIXES = ("right_", "left_")
"""Name prefixes of the two hands in a two-hand validation model (a one-hand model has none)."""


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
        still but agreed on 88.5% of the cup candidates (``experiments/results/bench_sim_h100_s6_*.json``).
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


# ------------------------------------------------------------------------------------------------------------
def _hands_of(hand) -> tuple:
    """``hand`` (one ``HandModel``) or ``(right, left)`` -> a tuple of 1 or 2 hands, checked."""
    hands = tuple(hand) if isinstance(hand, (tuple, list)) else (hand,)
    if len(hands) not in (1, 2):
        raise ValueError(f"a validation model has one hand or two (right, left), got {len(hands)}")
    if len(hands) == 2 and tuple(getattr(h, "side", None) for h in hands) != ("right", "left"):
        raise ValueError("a two-hand validation model takes (right hand, left hand), got sides "
                         f"{tuple(getattr(h, 'side', None) for h in hands)}")
    for h in hands:
        if not np.allclose(np.asarray(h.mount, np.float64), np.eye(4), atol=1e-9):
            raise ValueError("the validation model needs hands with identity mount (paper_hand(side))")
    return hands


def validation_xml(hand, spec, object_pos, object_quat=None, config: ValidationConfig | None = None,
                   mjcf_config=None, *, engine: str = "mjx", obstacles=(), static_boxes=()) -> str:
    """MJCF of the validation scene: hand on its mount + one object + table plane (+ disturbance motors).

    Args:
      hand: ``HandModel`` with identity ``mount`` (``paper_hand(side)``), or ``(right, left)``: both hands on
        their own mounts (names prefixed :data:`HAND_PREFIXES`; the two hands collide with each other, the
        left through contype 32), for grasps with both hands at once (:class:`BimanualCandidates`).
      spec: ``jaxhand.world.objects.ObjectSpec``.
      object_pos: ``[3]`` object body position (world, metres); e.g. ``(x, y, table_z + object_half_height)``.
      object_quat: optional ``[4]`` (w, x, y, z).
      config: :class:`ValidationConfig`. mjcf_config: ``jaxhand.world.mjcf.MJCFConfig``.
      engine: ``"mjx"`` or ``"c"`` (the C variant adds the hand-object contact sensor).
      obstacles: other objects on the table, a sequence of ``(ObjectSpec, pos [3], quat [4] | None)``: free
        bodies ``obstacle{i}`` that collide with the hand, the object and the table (contype 8, conaffinity
        1|2|4; not with each other), so a grasp that knocks into a neighbour shows.
      static_boxes: ``[M, 6]`` (centre xyz, half sizes xyz; world, metres): fixed boxes ``static{i}`` that
        collide with the hand only (contype 16, conaffinity 1), e.g. the unexplained depth of
        :func:`jaxhand.perception.occupancy.unexplained_boxes`: a hand that passes through them fails, while the object
        cannot lean on what is in truth something movable.

    Returns:
      str, a complete ``<mujoco>`` document. qpos: mount (6), hand (21) [, the left hand's mount (6) and hand
      (21)], object free joint (7), then 7 per obstacle; ctrl: mount (6), gears (22) [, the left hand's mount
      (6) and gears (22)], object force (3).

    Raises:
      ValueError: unknown engine, a hand with a non-identity mount, two hands not (right, left), bad object
        pose (via objects).
    """
    from jaxhand.world import objects as _objects

    cfg = default_config() if config is None else config
    if engine not in ("mjx", "c"):
        raise ValueError(f"engine must be 'mjx' or 'c', got {engine!r}")
    hands = _hands_of(hand)
    masks = [(HAND_CONTYPE, HAND_CONAFFINITY), (SECOND_HAND_CONTYPE, SECOND_HAND_CONAFFINITY)]
    prefixes = ("",) if len(hands) == 1 else HAND_PREFIXES
    all_parts = [_mjcf.hand_parts(h, mjcf_config, prefix=pre, mount=True, self_collision=False, contype=ct,
                                  conaffinity=ca) for h, pre, (ct, ca) in zip(hands, prefixes, masks)]
    obj = _objects.object_body_xml(spec, "object", object_pos, object_quat, contype=OBJECT_CONTYPE,
                                   conaffinity=OBJECT_CONAFFINITY, condim=cfg.object_condim)
    obs_xml, obs_assets = [], []
    for i, ob in enumerate(obstacles):
        ospec, opos, oquat = (tuple(ob) + (None,))[:3]
        obs_assets.append(_objects.object_asset_xml(ospec, f"obstacle{i}"))
        obs_xml.append(_objects.object_body_xml(ospec, f"obstacle{i}", opos, oquat, contype=OBSTACLE_CONTYPE,
                                                conaffinity=OBSTACLE_CONAFFINITY, condim=cfg.object_condim))
    sb = np.asarray(static_boxes, np.float64).reshape(-1, 6)
    if not np.all(np.isfinite(sb)) or np.any(sb[:, 3:] <= 0):
        raise ValueError("static_boxes must be finite [M, 6] rows (centre, positive half sizes)")
    obs_xml.extend(f'<geom name="static{i}" type="box" pos="{_mjcf._fmt(b[:3])}" size="{_mjcf._fmt(b[3:])}" '
                   f'contype="{STATIC_CONTYPE}" conaffinity="{STATIC_CONAFFINITY}" rgba="0.5 0.5 0.55 0.6"/>'
                   for i, b in enumerate(sb))
    fmax = max(4.0 * cfg.disturb_accel * spec.mass, 1e-3)
    numerics = []
    if cfg.max_contact_points is not None:
        numerics.append(f'<numeric name="max_contact_points" data="{int(cfg.max_contact_points)}"/>')
    if cfg.max_geom_pairs is not None:
        numerics.append(f'<numeric name="max_geom_pairs" data="{int(cfg.max_geom_pairs)}"/>')
    custom = f"<custom>\n{chr(10).join(numerics)}\n</custom>\n" if numerics else ""
    sensor = ""
    if engine == "c":
        sensor = "<sensor>\n" + "".join(
            f'<contact name="{pre}hand_object" subtree1="{parts.root}" body2="object" '
            'data="found dist" reduce="mindist" num="1"/>\n' for pre, parts in zip(prefixes, all_parts)) \
            + "</sensor>\n"
    motors = "\n".join(
        f'<motor name="disturb_{ax}" joint="object_free" gear="{_mjcf._fmt(g)}" '
        f'ctrlrange="{-fmax:.6g} {fmax:.6g}"/>'
        for ax, g in zip("xyz", np.eye(3, 6)))
    return (
        '<mujoco model="grasp_validation">\n'
        '<compiler angle="radian" autolimits="true"/>\n'
        f'<option timestep="{cfg.timestep:.10g}" integrator="implicitfast" solver="Newton" '
        f'iterations="{cfg.iterations}" ls_iterations="{cfg.ls_iterations}" cone="{cfg.cone}"/>\n'
        f"{custom}"
        f"<asset>\n{_objects.object_asset_xml(spec, 'object')}\n{chr(10).join(obs_assets)}\n</asset>\n"
        "<worldbody>\n"
        '<light pos="0 0 1.5" dir="0 0 -1"/>\n'
        f'<geom name="table" type="plane" size="2 2 0.05" pos="0 0 {cfg.table_z:.10g}" '
        f'contype="{TABLE_CONTYPE}" conaffinity="{TABLE_CONAFFINITY}" rgba="0.6 0.5 0.4 1"/>\n'
        f"{chr(10).join(p.body for p in all_parts)}\n{obj}\n{chr(10).join(obs_xml)}\n</worldbody>\n"
        f"<actuator>\n{chr(10).join(p.actuator for p in all_parts)}\n{motors}\n</actuator>\n{sensor}</mujoco>\n")


def _check_engine(engine: str) -> str:
    if engine not in ("mjx", "c"):
        raise ValueError(f"engine must be 'mjx' or 'c', got {engine!r}")
    return engine


def _mjx():
    """``mujoco.mjx``, imported without the lines its optional Warp backend prints to stdout when NVIDIA Warp is
    not installed ("Failed to import warp: ..."): jaxhand runs MJX's JAX backend only, so they are noise in a
    user's output. Anything else the import prints is passed on."""
    if "mujoco.mjx" in sys.modules:
        return sys.modules["mujoco.mjx"]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx
    rest = [ln for ln in buf.getvalue().splitlines()
            if not ln.startswith(("Failed to import warp:", "Failed to import mujoco_warp:"))]
    if rest:
        print("\n".join(rest))
    return mjx


def _cpu_device():
    """The host CPU device (the C path's JAX helpers run there), or the default device if JAX hides it."""
    try:
        return jax.devices("cpu")[0]
    except RuntimeError:
        return jax.devices()[0]


def _c_records(st, se, ck, adrs, nq, nv, expect, dt):
    """Checkpoint records of C rollouts: rollout ``state [n, T, nstate]`` and ``sensordata [n, T, ns]`` ->
    (qpos at the checkpoints [n, K, nq], hand-object penetration [n, K] (the deepest over the contact sensors
    at ``adrs``, one per hand), max |qvel| [n], reset [n])."""
    q = st[:, ck - 1, 1:1 + nq]
    pen = np.zeros(q.shape[:2])
    for adr in adrs:
        found = se[:, ck, adr] > 0
        pen = np.maximum(pen, np.where(found, np.maximum(-se[:, ck, adr + 1], 0.0), 0.0))
    vel = np.abs(st[:, :, 1 + nq:1 + nq + nv])
    vmax = np.where(np.isfinite(vel).all(axis=(1, 2)), vel.max(axis=(1, 2)), np.inf)
    reset = np.any(np.abs(st[:, :, 0] - expect) > 0.5 * dt, axis=1)
    return q, pen, vmax, reset


def _smooth(x):
    x = jnp.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


class GraspValidator:
    """Validation of grasp candidates on one object, in MJX and in MuJoCo C.

    Args:
      hand: ``HandModel`` (identity mount); or ``(right, left)`` for grasps with both hands at once, whose
        candidates are then :class:`BimanualCandidates` (both hands follow one schedule; the verdict's
        displacement is the larger of the object's displacements in either hand, the penetration the deepest
        of either hand's contacts, the table check covers both hands).
      spec: ``ObjectSpec`` of the object.
      object_pos: ``[3]`` object position (world); default: resting upright on the table at the origin.
      object_quat: optional ``[4]`` (w, x, y, z).
      config: :class:`ValidationConfig`; mjcf_config: ``MJCFConfig`` of the hand.
      obstacles: other objects on the table (see :func:`validation_xml`); their free joints follow the
        object's in qpos. Default none. static_boxes: fixed boxes ``[M, 6]`` (see :func:`validation_xml`).

    Attributes:
      config, hand (the first hand), hands (all), spec; ``xml`` / ``xml_c`` (MJX / C variants), ``model`` /
      ``model_c`` (MjModel), ``mjx_model`` (created on first MJX use), ``T`` (steps), ``nu``; index slices
      ``q_mount`` (0:6), ``q_hand`` (6:27), ``q_object`` (27:34; 54:61 with two hands) into qpos.

    Raises:
      ValueError: as :func:`validation_xml`.
    """

    def __init__(self, hand, spec, object_pos=None, object_quat=None, config: ValidationConfig | None = None,
                 mjcf_config=None, obstacles=(), static_boxes=()):
        from jaxhand.world import objects as _objects

        self.config = default_config() if config is None else config
        if not isinstance(self.config, ValidationConfig):
            raise TypeError(f"config must be a ValidationConfig, got {type(self.config).__name__}")
        self.hands = _hands_of(hand)
        self.hand, self.spec = self.hands[0], spec
        H = len(self.hands)
        self.mjcf_config = _mjcf.default_config() if mjcf_config is None else mjcf_config
        if object_pos is None:
            object_pos = (0.0, 0.0, _objects.object_rest_z(spec, self.config.table_z))
        self.object_pos = np.asarray(object_pos, np.float64)
        self.obstacles = tuple(obstacles)
        self.static_boxes = np.asarray(static_boxes, np.float64).reshape(-1, 6)
        self.xml = validation_xml(hand, spec, object_pos, object_quat, self.config, self.mjcf_config, engine="mjx",
                                  obstacles=self.obstacles, static_boxes=self.static_boxes)
        self.xml_c = validation_xml(hand, spec, object_pos, object_quat, self.config, self.mjcf_config, engine="c",
                                    obstacles=self.obstacles, static_boxes=self.static_boxes)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.model_c = mujoco.MjModel.from_xml_string(self.xml_c)
        m = self.model
        o = 27 * H                                     # the object's free joint follows the hands' 27 each
        self._o = o
        self.q_mount, self.q_hand, self.q_object = slice(0, 6), slice(6, 27), slice(o, o + 7)
        self.prefixes = ("",) if H == 1 else HAND_PREFIXES
        names = [m.joint(i).name for i in range(m.njnt)]
        want = [n for pre, h in zip(self.prefixes, self.hands)
                for n in [pre + j for j in _mjcf.MOUNT_JOINTS] + [pre + j for j in h.joint_names]]
        if names[:o] != want or m.jnt_qposadr[m.joint("object_free").id] != o or \
                m.nq != o + 7 + 7 * len(self.obstacles):
            raise RuntimeError("unexpected qpos layout of the validation model")
        self.T = self.config.total_steps
        self.nu = m.nu
        self.object_body = m.body("object").id
        self.object_geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] == self.object_body
                                      and m.geom_contype[g] | m.geom_conaffinity[g]], np.int32)
        hand_bodies = {m.body(n).id for h, pre in zip(self.hands, self.prefixes)
                       for n in _mjcf.hand_parts(h, self.mjcf_config, prefix=pre, mount=True).body_names}
        self.hand_geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] in hand_bodies
                                    and m.geom_contype[g] | m.geom_conaffinity[g]], np.int32)
        self.object_mass = float(m.body_subtreemass[self.object_body])
        self.force = float(self.config.disturb_accel * self.object_mass)
        self.object_z0 = float(m.qpos0[o + 2])
        self._obstacle_xy0 = jnp.asarray(np.asarray(m.qpos0[o + 7:], np.float32).reshape(-1, 7)[:, :2])
        mc = self.model_c
        self._sensor_adrs = tuple(int(mc.sensor_adr[mc.sensor(f"{pre}hand_object").id]) for pre in self.prefixes)
        self._sensor_adr = self._sensor_adrs[0]
        # table check: per finger (MCP/CMC, PIP/MCP, DIP/IP, tip) capsule radii; palm box in the palm frame
        c = self.mjcf_config
        radii = []
        for f in range(5):
            r1, r2, r3 = c.thumb_radius if f == 0 else c.finger_radius
            radii.append([r1, max(r1, r2), max(r2, r3), r3])
        self._tip_radii = jnp.asarray(np.array(radii, np.float32).reshape(-1))
        palm = [_mjcf.palm_points(h, c) for h in self.hands]
        self._palm_points = [jnp.asarray(pts, jnp.float32) for pts, _ in palm]
        self._palm_radius = float(palm[0][1])
        self._lo = [np.asarray(h.lower, np.float32) for h in self.hands]
        self._hi = [np.asarray(h.upper, np.float32) for h in self.hands]
        self._mjx_model = None
        self._mjx_fn = None
        self._cin_fn = None
        self._eval_fn = None
        self.last_c_timing = None

    # -- schedule ----------------------------------------------------------------------------------------
    def _parts(self, c) -> tuple:
        """Per-hand :class:`GraspCandidates` of candidates ``c`` (batched or one row)."""
        return c.hands() if isinstance(c, BimanualCandidates) else (c,)

    def _whole(self, parts):
        return parts[0] if len(parts) == 1 else BimanualCandidates(*parts)

    def _checked(self, cands):
        """``cands.checked()``, of the kind this model's hands take."""
        want = GraspCandidates if len(self.hands) == 1 else BimanualCandidates
        if not isinstance(cands, want):
            raise TypeError(f"a validator with {len(self.hands)} hand(s) takes {want.__name__}, got "
                            f"{type(cands).__name__}")
        return cands.checked()

    def _sanitize(self, c):
        """(candidates with non-finite rows replaced by a safe stand-in, invalid [B] bool); a row of two hands
        is invalid when either hand's is, and then both get their stand-in (the second hand 0.3 m along +y)."""
        parts = self._parts(c)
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
            pick = lambda s, x: jnp.where(bad[:, None], s, x)
            out.append(jax.tree.map(pick, safe, p))
        return self._whole(out), bad

    def _start(self, c1: GraspCandidates):
        """Per candidate (no batch dim): start and grasp mount targets, hinge angles, unit approach."""
        a = c1.approach / jnp.linalg.norm(c1.approach)
        m6 = _mjcf.mount_qpos(c1.wrist_pos, c1.wrist_quat)
        p0 = c1.wrist_pos - self.config.approach_distance * a
        return p0, c1.wrist_pos, m6[3:]

    def _ctrl_at(self, c1, t, force=None):
        """Controls ``[nu]`` at step index ``t`` (float scalar) for one candidate (one row of each hand);
        ``force``: disturbance magnitude (newtons; default this object's ``disturb_accel * mass``)."""
        cfg = self.config
        ta, tc, tl, th = cfg.approach_steps, cfg.close_steps, cfg.lift_steps, cfg.hold_steps
        s_app = _smooth((t + 1.0) / ta)
        s_cl = _smooth((t + 1.0 - ta) / tc)
        s_lift = _smooth((t + 1.0 - ta - tc) / tl)
        hands = []
        for h, p in enumerate(self._parts(c1)):
            p0, pw, ang = self._start(p)
            pos = p0 + (pw - p0) * s_app + jnp.asarray([0.0, 0.0, cfg.lift_height], jnp.float32) * s_lift
            q = jnp.clip(p.q_pre + (p.q_close - p.q_pre) * s_cl, jnp.asarray(self._lo[h]), jnp.asarray(self._hi[h]))
            hands += [pos, ang, _mjcf.gear_ctrl(q)]
        td = t - (ta + tc + tl + th)
        j = jnp.floor(td / cfg.disturb_steps).astype(jnp.int32)
        on = (td >= 0) & (j < 6)
        f = jnp.where(on, self.force if force is None else force, 0.0) * jnp.asarray(_DIRS)[jnp.clip(j, 0, 5)]
        return jnp.concatenate(hands + [f]).astype(jnp.float32)

    def controls(self, cands):
        """``[B, T, nu]`` float32 controls of the whole schedule (the C engine's input; MJX computes the same
        values step by step in-graph). Non-finite candidates get the stand-in's controls."""
        return self._c_inputs(self._checked(cands))[0]

    def initial_qpos(self, cands):
        """``[B, nq]`` float32 initial joint values (mounts at the approach start, fingers at ``q_pre``)."""
        return self._c_inputs(self._checked(cands))[1]

    def _qpos0_one(self, c1):
        q0 = jnp.asarray(self.model.qpos0, jnp.float32)
        for h, p in enumerate(self._parts(c1)):
            p0, _, ang = self._start(p)
            b = 27 * h
            q = jnp.clip(p.q_pre, jnp.asarray(self._lo[h]), jnp.asarray(self._hi[h]))
            q0 = q0.at[b:b + 3].set(p0).at[b + 3:b + 6].set(ang).at[b + 6:b + 27].set(q)
        return q0

    # -- MJX ---------------------------------------------------------------------------------------------
    @property
    def mjx_model(self):
        """The MJX model (built on first use, then cached). Built under ``jax.ensure_compile_time_eval`` so
        that a first use inside a ``jit`` / ``shard_map`` trace still caches concrete device arrays, not that
        trace's tracers (which would leak into every later call).

        Raises: RuntimeError if the build still produced tracers (nothing is cached then)."""
        if self._mjx_model is None:
            mjx = _mjx()
            with jax.ensure_compile_time_eval():
                mx = mjx.put_model(self.model)
            if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(mx)):
                raise RuntimeError("GraspValidator.mjx_model was built inside a JAX trace and holds tracers; "
                                   "touch validator.mjx_model once outside jit / shard_map first")
            self._mjx_model = mx
        return self._mjx_model

    def _rollout_one(self, mx, c1, qpos_object=None, force=None):
        """One candidate's MJX rollout; ``qpos_object`` ``[7]`` (optional): the object's initial free-joint
        pose instead of the model's; ``force``: the disturbance magnitude instead of this object's."""
        mjx = _mjx()
        ck = jnp.asarray(self.config.checkpoints, jnp.int32)
        obj_g = jnp.asarray(self.object_geoms)
        hand_g = jnp.asarray(self.hand_geoms)
        d = mjx.make_data(mx)
        q0 = self._qpos0_one(c1)
        if qpos_object is not None:
            q0 = q0.at[self.q_object].set(qpos_object)
        d = d.replace(qpos=q0.astype(d.qpos.dtype))
        nq = d.qpos.shape[0]

        def body(carry, i):
            d, rec_q, rec_p, vmax = carry
            t = i.astype(jnp.float32)
            qpre = d.qpos
            d = d.replace(ctrl=self._ctrl_at(c1, t, force).astype(d.ctrl.dtype))
            d = mjx.step(mx, d)
            con = d._impl.contact
            ho = ((jnp.isin(con.geom1, obj_g) & jnp.isin(con.geom2, hand_g))
                  | (jnp.isin(con.geom2, obj_g) & jnp.isin(con.geom1, hand_g)))
            pen = jnp.max(jnp.where(ho, -con.dist, 0.0), initial=0.0)
            hit = i == ck                                           # [K]
            rec_q = jnp.where(hit[:, None], qpre[None, :], rec_q)
            rec_p = jnp.where(hit, pen, rec_p)
            v = jnp.max(jnp.abs(d.qvel))
            vmax = jnp.where(jnp.isfinite(v), jnp.maximum(vmax, v), jnp.inf)
            return (d, rec_q, rec_p, vmax), None

        K = len(self.config.checkpoints)
        init = (d, jnp.zeros((K, nq), d.qpos.dtype), jnp.zeros((K,), d.qpos.dtype), jnp.zeros((), d.qpos.dtype))
        (d, rec_q, rec_p, vmax), _ = jax.lax.scan(body, init, jnp.arange(self.T, dtype=jnp.int32))
        return rec_q, rec_p, vmax

    def _mjx_run(self, mx, c):
        c, invalid = self._sanitize(c)
        rec_q, rec_p, vmax = jax.vmap(self._rollout_one, in_axes=(None, 0))(mx, c)
        records = dict(qpos=rec_q, penetration=rec_p, max_speed=vmax,
                       reset=jnp.zeros(rec_p.shape[0], bool), invalid=invalid)
        return records, self.evaluate(records)

    def run_mjx(self, cands):
        """Simulate in MJX (one jit(vmap(scan)) per batch size, compiled once and cached).

        Returns:
          ``(records, ValidationResult)``; records: ``qpos [B, 3, nq]`` at the checkpoints, ``penetration
          [B, 3]``, ``max_speed [B]``, ``reset [B]`` (always False), ``invalid [B]``.
        Raises:
          ValueError / TypeError: bad candidate shapes or types (:class:`BimanualCandidates` for two hands).
        """
        c = self._checked(cands)
        if self._mjx_fn is None:
            self._mjx_fn = jax.jit(self._mjx_run)
        return self._mjx_fn(self.mjx_model, c)

    def validate_mjx(self, cands: GraspCandidates) -> ValidationResult:
        """MJX verdicts ``[B]`` (see :meth:`run_mjx`)."""
        return self.run_mjx(cands)[1]

    # -- MuJoCo C ----------------------------------------------------------------------------------------
    def run_c(self, cands: GraspCandidates, nthread: Optional[int] = None, chunk: int = 1024):
        """Simulate on MuJoCo's C engine through ``mujoco.rollout`` with ``nthread`` threads (default: all
        CPUs), ``chunk`` candidates per rollout call (bounds the state buffers: chunk x T x nstate float64).

        Returns:
          ``(records, ValidationResult)`` as :meth:`run_mjx` (``reset`` flags MuJoCo's automatic reset).
        Raises:
          ValueError / TypeError: bad candidate shapes or types, chunk < 1.
        """
        import os
        import time

        from mujoco import rollout

        if chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}")
        t_start = time.perf_counter()
        cpu = _cpu_device()
        with jax.default_device(cpu):
            c = jax.device_put(self._checked(cands), cpu)
        invalid = np.zeros(c.batch_size, bool)
        m = self.model_c
        nthread = (os.cpu_count() or 1) if nthread is None else int(nthread)
        B, T, K = c.batch_size, self.T, len(self.config.checkpoints)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        nstate = mujoco.mj_stateSize(m, spec)
        d0 = mujoco.MjData(m)
        st0 = np.zeros(nstate)
        mujoco.mj_getState(m, d0, st0, spec)
        ck = np.asarray(self.config.checkpoints)
        out_q = np.zeros((B, K, m.nq))
        out_p = np.zeros((B, K))
        vmax = np.zeros(B)
        reset = np.zeros(B, bool)
        datas = [mujoco.MjData(m) for _ in range(max(nthread, 1))]
        n = min(chunk, B)
        state = np.empty((n, T, nstate))
        sens = np.empty((n, T, m.nsensordata))
        nq, nv = m.nq, m.nv
        expect = (np.arange(1, T + 1) * m.opt.timestep)[None]
        t_prep = t_sim = 0.0
        with rollout.Rollout(nthread=nthread) as r:
            for b0 in range(0, B, n):
                t0 = time.perf_counter()
                b1 = min(B, b0 + n)
                k = b1 - b0
                # pad the last chunk to n rows so the control function compiles once
                idx = np.minimum(np.arange(b0, b0 + n), B - 1)
                with jax.default_device(cpu):
                    ctrl, qpos0, bad = self._c_inputs(c[idx])
                invalid[b0:b1] = np.asarray(bad)[:k]
                ctrl = np.asarray(ctrl, np.float64)[:k]
                init = np.tile(st0, (k, 1))
                init[:, 1:1 + nq] = np.asarray(qpos0, np.float64)[:k]
                st, se = state[:k], sens[:k]
                t1 = time.perf_counter()
                r.rollout(m, datas, init, ctrl, state=st, sensordata=se)
                t2 = time.perf_counter()
                out_q[b0:b1], out_p[b0:b1], vmax[b0:b1], reset[b0:b1] = _c_records(
                    st, se, ck, self._sensor_adrs, nq, nv, expect, m.opt.timestep)
                t_prep += (t1 - t0) + (time.perf_counter() - t2)
                t_sim += t2 - t1
        records = dict(qpos=out_q.astype(np.float32), penetration=out_p.astype(np.float32),
                       max_speed=vmax.astype(np.float32), reset=reset, invalid=invalid)
        with jax.default_device(cpu):
            if self._eval_fn is None:
                self._eval_fn = jax.jit(self.evaluate)
            res = self._eval_fn(jax.device_put(records, cpu))
            res = jax.block_until_ready(res)
        self.last_c_timing = dict(total=time.perf_counter() - t_start, rollout=t_sim, io=t_prep)
        return records, res

    def _c_inputs(self, c: GraspCandidates):
        if self._cin_fn is None:
            def f(c):
                c, bad = self._sanitize(c)
                t = jnp.arange(self.T, dtype=jnp.float32)
                ctrl = jax.vmap(lambda c1: jax.vmap(lambda tt: self._ctrl_at(c1, tt))(t))(c)
                return ctrl, jax.vmap(self._qpos0_one)(c), bad
            self._cin_fn = jax.jit(f)
        return self._cin_fn(c)

    def warm_c(self, batch_size: int, chunk: int = 1024) -> None:
        """Compile the C path's JAX helpers (controls per chunk, verdicts per batch) for these sizes, so that
        a following :meth:`run_c` of ``batch_size`` candidates times only the engine (benchmarks)."""
        if batch_size < 1 or chunk < 1:
            raise ValueError(f"batch_size and chunk must be >= 1, got {batch_size}, {chunk}")
        n = min(chunk, batch_size)
        cpu = _cpu_device()
        z = lambda *s: np.zeros(s, np.float32)
        dummy = self._whole([GraspCandidates(wrist_pos=z(n, 3), wrist_quat=z(n, 4) + np.array([1, 0, 0, 0], np.float32),
                                             approach=z(n, 3) + np.array([0, 0, -1], np.float32), q_pre=z(n, 21),
                                             q_close=z(n, 21)) for _ in self.hands])
        K = len(self.config.checkpoints)
        rec = dict(qpos=z(batch_size, K, self.model.nq), penetration=z(batch_size, K), max_speed=z(batch_size),
                   reset=np.zeros(batch_size, bool), invalid=np.zeros(batch_size, bool))
        with jax.default_device(cpu):
            jax.block_until_ready(self._c_inputs(jax.device_put(dummy, cpu)))
            if self._eval_fn is None:
                self._eval_fn = jax.jit(self.evaluate)
            jax.block_until_ready(self._eval_fn(jax.device_put(rec, cpu)))

    def validate_c(self, cands: GraspCandidates, nthread: Optional[int] = None, chunk: int = 1024):
        """MuJoCo C verdicts ``[B]`` (see :meth:`run_c`)."""
        return self.run_c(cands, nthread=nthread, chunk=chunk)[1]

    def validate(self, cands, engine: str = "mjx") -> ValidationResult:
        """Verdicts ``[B]`` on ``engine``: "mjx" (:meth:`validate_mjx`) or "c" (:meth:`validate_c`)."""
        return {"mjx": self.validate_mjx, "c": self.validate_c}[_check_engine(engine)](cands)

    # -- verdict -----------------------------------------------------------------------------------------
    def hand_lowest_z(self, qpos):
        """``[...]`` lowest z (world) of the hands' capsules (fingers and palm) from joint values ``qpos [...,
        nq]`` (or the hands' first ``27 * hands``: mount + hand each), by the D-H FK of ``jaxhand.kinematics.hand``."""
        qpos = jnp.asarray(qpos)
        low = None
        for h, hand in enumerate(self.hands):
            b = 27 * h
            p, R = _mjcf.mount_pose(qpos[..., b:b + 6])
            fk = hand.fk(qpos[..., b + 6:b + 27])
            pts = fk.frames[..., 1:, :3, 3]                                   # [..., 20, 3] MCP, PIP, DIP, tip
            z = jnp.einsum("...j,...kj->...k", R[..., 2, :], pts) + p[..., None, 2] - self._tip_radii
            pc = (jnp.einsum("...ij,kj->...ki", fk.palm[..., :3, :3], self._palm_points[h])
                  + fk.palm[..., None, :3, 3])
            zc = jnp.einsum("...j,...kj->...k", R[..., 2, :], pc) + p[..., None, 2] - self._palm_radius
            lz = jnp.minimum(jnp.min(z, -1), jnp.min(zc, -1))
            low = lz if low is None else jnp.minimum(low, lz)
        return low

    def evaluate(self, records, object_z0=None, obstacle_xy0=None) -> ValidationResult:
        """Verdicts from checkpoint records (see the module docstring). JAX; jit-able.

        Args:
          records: dict with ``qpos [B, 3, nq]``, ``penetration [B, 3]``, ``max_speed [B]``, ``reset [B]``,
            ``invalid [B]`` (as returned by :meth:`run_mjx` / :meth:`run_c`).
          object_z0: optional ``[B]`` initial object heights (metres; rows simulated on other object
            hypotheses, :class:`RobustValidator`); default this model's.
          obstacle_xy0: optional ``[B, n_obstacles, 2]`` initial obstacle positions (world xy, metres; rows
            with obstacles at other places); default this model's.
        """
        cfg = self.config
        q = jnp.asarray(records["qpos"], jnp.float32)
        pen_ck = jnp.asarray(records["penetration"], jnp.float32)
        o = self._o
        p_obj = q[..., o:o + 3]
        z0 = self.object_z0 if object_z0 is None else jnp.asarray(object_z0, jnp.float32)
        lift = p_obj[:, 2, 2] - z0
        disp = None
        for h in range(len(self.hands)):       # with two hands: the object must stay put in both
            p_h, R_h = _mjcf.mount_pose(q[..., 27 * h:27 * h + 6])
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
        n_obs = (q.shape[-1] - o - 7) // 7
        if n_obs:
            ob = q[:, 2, o + 7:o + 7 + 7 * n_obs].reshape(q.shape[0], n_obs, 7)
            xy0 = self._obstacle_xy0 if obstacle_xy0 is None else jnp.asarray(obstacle_xy0, jnp.float32)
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
