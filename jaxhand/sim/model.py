"""The validation model: the scene (:func:`validation_spec`, a ``mujoco.MjSpec``), compiled for MJX and for MuJoCo C, and its
layout (:class:`Layout`), every qpos, ctrl and sensor address looked up by name in the compiled model.

The scene is the hand on its actuated arm mount (:mod:`jaxhand.world.mjcf`), ONE object
(:func:`jaxhand.world.objects.add_object`) resting on a table plane at ``z = table_z``, and three force
motors on the object's free joint (world x, y, z) that apply the disturbance. Contacts are pruned through
contype/conaffinity to hand-object and object-table pairs only (hand geoms: contype 1, conaffinity 0; object:
contype 2, conaffinity 1|4; table: contype 4, conaffinity 0; optional neighbours collide with hand, object
and table, optional static boxes with the hand only); MJX pays for every candidate pair every step,
MuJoCo C only for the pairs its broad phase finds, so pruning is what lets MJX win. Two hands: both on their
own mounts (names prefixed ``right_`` / ``left_``), the left hand's geoms with contype 32 so the two hands
collide with each other and never with themselves.

Penetration: MJX reads ``Data``'s contact array (hand-object pairs); the C model carries one extra
contact sensor (subtree of the mount against the object body, data "found dist", reduce "mindist") per hand (MJX
has no subtree contact sensor, so only the C variant of the model has it; sensors do not change the dynamics).
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from jaxhand.sim.config import ValidationConfig, check_engine
from jaxhand.world import mjcf as _mjcf
from jaxhand.world import objects as _objects
from jaxhand.world.spec_util import new_spec, rounded, rounded1

__all__ = ["HAND_PREFIXES", "validation_spec", "validation_xml", "hands_of", "Layout", "ValidationModel"]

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




def hands_of(hand) -> tuple:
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


def validation_spec(hand, spec, object_pos, object_quat=None, config: ValidationConfig | None = None,
                    mjcf_config=None, *, engine: str = "mjx", obstacles=(), static_boxes=()):
    """The validation scene as a ``mujoco.MjSpec``: hand on its mount + one object + table plane (+ disturbance
    motors).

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
      ``mujoco.MjSpec``. qpos: mount (6), hand (21) [, the left hand's mount (6) and hand (21)], object free
      joint (7), then 7 per obstacle; ctrl: mount (6), gears (22) [, the left hand's mount (6) and gears (22)],
      object force (3).

    Raises:
      ValueError: unknown engine, a hand with a non-identity mount, two hands not (right, left), bad object
        pose (via objects).
    """
    cfg = ValidationConfig() if config is None else config
    check_engine(engine)
    hands = hands_of(hand)
    sb = np.asarray(static_boxes, np.float64).reshape(-1, 6)
    if not np.all(np.isfinite(sb)) or np.any(sb[:, 3:] <= 0):
        raise ValueError("static_boxes must be finite [M, 6] rows (centre, positive half sizes)")
    G = mujoco.mjtGeom
    mj = new_spec("grasp_validation", rounded1(cfg.timestep, 10))
    opt = mj.option
    opt.solver, opt.iterations, opt.ls_iterations = mujoco.mjtSolver.mjSOL_NEWTON, cfg.iterations, cfg.ls_iterations
    opt.cone = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}[cfg.cone]
    for name in ("max_contact_points", "max_geom_pairs"):
        if getattr(cfg, name) is not None:
            mj.add_numeric(name=name, data=[float(int(getattr(cfg, name)))], size=1)
    wb = mj.worldbody
    wb.add_light(pos=[0, 0, 1.5], dir=[0, 0, -1])
    wb.add_geom(name="table", type=G.mjGEOM_PLANE, size=[2, 2, 0.05], pos=[0, 0, rounded1(cfg.table_z, 10)],
                contype=TABLE_CONTYPE, conaffinity=TABLE_CONAFFINITY, rgba=[0.6, 0.5, 0.4, 1])
    masks = [(HAND_CONTYPE, HAND_CONAFFINITY), (SECOND_HAND_CONTYPE, SECOND_HAND_CONAFFINITY)]
    prefixes = ("",) if len(hands) == 1 else HAND_PREFIXES
    all_parts = [_mjcf.add_hand(mj, h, mjcf_config, prefix=pre, mount=True, self_collision=False, contype=ct,
                                conaffinity=ca) for h, pre, (ct, ca) in zip(hands, prefixes, masks)]
    _objects.add_object(mj, spec, "object", object_pos, object_quat, contype=OBJECT_CONTYPE,
                        conaffinity=OBJECT_CONAFFINITY, condim=cfg.object_condim)
    for i, ob in enumerate(obstacles):
        ospec, opos, oquat = (tuple(ob) + (None,))[:3]
        _objects.add_object(mj, ospec, f"obstacle{i}", opos, oquat, contype=OBSTACLE_CONTYPE,
                            conaffinity=OBSTACLE_CONAFFINITY, condim=cfg.object_condim)
    for i, b in enumerate(sb):
        wb.add_geom(name=f"static{i}", type=G.mjGEOM_BOX, pos=rounded(b[:3], 10), size=rounded(b[3:], 10),
                    contype=STATIC_CONTYPE, conaffinity=STATIC_CONAFFINITY, rgba=[0.5, 0.5, 0.55, 0.6])
    fmax = rounded1(max(4.0 * cfg.disturb_accel * spec.mass, 1e-3), 6)
    for ax, g in zip("xyz", np.eye(3, 6)):
        mj.add_actuator(name=f"disturb_{ax}", target="object_free", trntype=mujoco.mjtTrn.mjTRN_JOINT,
                        gear=list(g), ctrlrange=[-fmax, fmax])
    if engine == "c":
        # found (bit 0) and dist (bit 3) of the nearest contact (reduce 1: mindist), one contact
        data = (1 << int(mujoco.mjtConDataField.mjCONDATA_FOUND)) | (1 << int(mujoco.mjtConDataField.mjCONDATA_DIST))
        for pre, parts in zip(prefixes, all_parts):
            mj.add_sensor(name=f"{pre}hand_object", type=mujoco.mjtSensor.mjSENS_CONTACT,
                          objtype=mujoco.mjtObj.mjOBJ_XBODY, objname=parts.root, reftype=mujoco.mjtObj.mjOBJ_BODY,
                          refname="object", intprm=[data, 1, 1])
    return mj


def validation_xml(hand, spec, object_pos, object_quat=None, config: ValidationConfig | None = None,
                   mjcf_config=None, *, engine: str = "mjx", obstacles=(), static_boxes=()) -> str:
    """MJCF text of :func:`validation_spec` (MuJoCo's writer: numbers to 6 significant digits). Raises: as
    :func:`validation_spec`."""
    return validation_spec(hand, spec, object_pos, object_quat, config, mjcf_config, engine=engine,
                           obstacles=obstacles, static_boxes=static_boxes).to_xml()


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where everything sits in a validation model's qpos and ctrl (every address found by name).

    Attributes:
      hand_qpos: per hand, the qpos address of its ``mount_x`` joint; its 6 mount joints and its 21 hand joints
        (``hand.joint_names`` order) follow.
      hand_ctrl: per hand, the ctrl address of its first mount actuator; 6 mount servos and 22 gears follow
        (the hands' controls come first, in hand order, then the disturbance motors).
      object_qpos: qpos address of the object's free joint (7: position, quaternion w x y z).
      object_dofs: dof slice of the object's free joint.
      obstacle_qpos: per obstacle, the qpos address of its free joint (one block after the object's).
      disturb_ctrl: ctrl address of the x disturbance motor (y and z follow).
      sensors: per hand, the sensordata address of its hand-object contact sensor (C model).
      nq, nu: sizes. qpos0: ``[nq]`` float32 initial joint values. lower, upper: per hand ``[21]`` float32
        joint limits.
    """

    hand_qpos: tuple
    hand_ctrl: tuple
    object_qpos: int
    object_dofs: slice
    obstacle_qpos: tuple
    disturb_ctrl: int
    sensors: tuple
    nq: int
    nu: int
    qpos0: np.ndarray
    lower: tuple
    upper: tuple

    @property
    def q_object(self) -> slice:
        return slice(self.object_qpos, self.object_qpos + 7)


def _layout(m, mc, hands, prefixes, parts, n_obstacles: int) -> Layout:
    """The :class:`Layout` of MJX model ``m`` (and C model ``mc``, for the sensors), by name."""
    hand_qpos, hand_ctrl = [], []
    for h, pre, p in zip(hands, prefixes, parts):
        joints = [pre + j for j in _mjcf.MOUNT_JOINTS] + [pre + j for j in h.joint_names]
        adr = [int(m.jnt_qposadr[m.joint(n).id]) for n in joints]
        if adr != list(range(adr[0], adr[0] + 27)):
            raise RuntimeError(f"unexpected qpos layout of the validation model for hand {pre or h.side!r}")
        hand_qpos.append(adr[0])
        act = [m.actuator(n).id for n in p.actuator_names]
        if act != list(range(act[0], act[0] + 28)):
            raise RuntimeError(f"unexpected ctrl layout of the validation model for hand {pre or h.side!r}")
        hand_ctrl.append(act[0])
    disturb = [m.actuator(f"disturb_{ax}").id for ax in "xyz"]
    # the schedule writes the controls as one vector: each hand's 28 in hand order, then the disturbance
    if hand_ctrl != [28 * h for h in range(len(hands))] or disturb != [28 * len(hands) + k for k in range(3)] \
            or m.nu != 28 * len(hands) + 3:
        raise RuntimeError("unexpected ctrl layout of the validation model")
    free = m.joint("object_free").id
    dof = int(m.jnt_dofadr[free])
    obstacles = [int(m.jnt_qposadr[m.joint(f"obstacle{i}_free").id]) for i in range(n_obstacles)]
    # the verdict reads the obstacles' free joints as one block after the object's
    if obstacles != [int(m.jnt_qposadr[free]) + 7 * (i + 1) for i in range(n_obstacles)]:
        raise RuntimeError("unexpected qpos layout of the validation model's obstacles")
    return Layout(hand_qpos=tuple(hand_qpos), hand_ctrl=tuple(hand_ctrl), object_qpos=int(m.jnt_qposadr[free]),
                  object_dofs=slice(dof, dof + 6),
                  obstacle_qpos=tuple(obstacles),
                  disturb_ctrl=disturb[0],
                  sensors=tuple(int(mc.sensor_adr[mc.sensor(f"{pre}hand_object").id]) for pre in prefixes),
                  nq=int(m.nq), nu=int(m.nu), qpos0=np.asarray(m.qpos0, np.float32),
                  lower=tuple(np.asarray(h.lower, np.float32) for h in hands),
                  upper=tuple(np.asarray(h.upper, np.float32) for h in hands))


class ValidationModel:
    """The validation scene of one object (and optional neighbours and static boxes) for one or two hands,
    compiled as ``model`` (MJX variant) and ``model_c`` (C variant, with the contact sensors), its
    :class:`Layout` and the object's and hands' geometry the verdict needs.

    Args: as :class:`jaxhand.sim.GraspValidator`.

    Attributes:
      config, mjcf_config, hands, prefixes, spec, object_pos, obstacles, static_boxes; ``mjspec`` /
      ``mjspec_c`` (the ``mujoco.MjSpec`` s), ``xml`` / ``xml_c`` (their MJCF text), ``model`` / ``model_c``; ``layout``; ``T`` (steps); ``object_body`` (body id), ``object_geoms`` /
      ``hand_geoms`` (colliding geom ids), ``object_mass`` (kg), ``force`` (newtons of the disturbance),
      ``object_z0`` (initial object height), ``obstacle_xy0`` (``[n, 2]`` float32 initial obstacle positions).

    Raises: ValueError as :func:`validation_spec`; RuntimeError when the compiled layout is not the expected one.
    """

    def __init__(self, hand, spec, object_pos=None, object_quat=None, config: ValidationConfig | None = None,
                 mjcf_config=None, obstacles=(), static_boxes=()):
        self.config = ValidationConfig() if config is None else config
        if not isinstance(self.config, ValidationConfig):
            raise TypeError(f"config must be a ValidationConfig, got {type(self.config).__name__}")
        self.hands = hands_of(hand)
        self.spec = spec
        self.prefixes = ("",) if len(self.hands) == 1 else HAND_PREFIXES
        self.mjcf_config = _mjcf.default_config() if mjcf_config is None else mjcf_config
        if object_pos is None:
            object_pos = (0.0, 0.0, _objects.object_rest_z(spec, self.config.table_z))
        self.object_pos = np.asarray(object_pos, np.float64)
        self.obstacles = tuple(obstacles)
        self.static_boxes = np.asarray(static_boxes, np.float64).reshape(-1, 6)
        self.mjspec, self.mjspec_c = (validation_spec(hand, spec, object_pos, object_quat, self.config,
                                                      self.mjcf_config, engine=e, obstacles=self.obstacles,
                                                      static_boxes=self.static_boxes) for e in ("mjx", "c"))
        self.model = self.mjspec.compile()
        self.model_c = self.mjspec_c.compile()
        m = self.model
        parts = [_mjcf.hand_parts(h, self.mjcf_config, prefix=pre, mount=True)
                 for h, pre in zip(self.hands, self.prefixes)]
        self.layout = _layout(m, self.model_c, self.hands, self.prefixes, parts, len(self.obstacles))
        self.T = self.config.total_steps
        self.object_body = m.body("object").id
        self.object_geoms = self._colliding({self.object_body})
        self.hand_geoms = self._colliding({m.body(n).id for p in parts for n in p.body_names})
        self.object_mass = float(m.body_subtreemass[self.object_body])
        self.force = float(self.config.disturb_accel * self.object_mass)
        o = self.layout.object_qpos
        self.object_z0 = float(m.qpos0[o + 2])
        self.obstacle_xy0 = np.asarray([m.qpos0[a:a + 2] for a in self.layout.obstacle_qpos],
                                       np.float32).reshape(-1, 2)

    @property
    def xml(self) -> str:
        """MJCF text of ``mjspec`` (MuJoCo's writer: numbers to 6 significant digits)."""
        return self.mjspec.to_xml()

    @property
    def xml_c(self) -> str:
        """MJCF text of ``mjspec_c``."""
        return self.mjspec_c.to_xml()

    def _colliding(self, bodies: set) -> np.ndarray:
        """``[n]`` int32 ids of the geoms of ``bodies`` that take part in collisions."""
        m = self.model
        return np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] in bodies
                         and m.geom_contype[g] | m.geom_conaffinity[g]], np.int32)
