"""The paper's 21-DOF hand as a MuJoCo model (``mujoco.MjSpec``), built from the same ``HandModel`` as the D-H
kinematics.

``add_hand(mjspec, hand)`` adds the hand (bodies, actuators, contact exclusions) to a spec that composes it with
other things (scenes, validation models) and returns the names it added (:class:`HandMJCF`);
``hand_spec(hand)`` is a standalone model with the hand base fixed at ``hand.mount`` (the world origin for
``paper_hand``); ``mounted_hand_spec(hand)`` puts the same hand on an actuated arm mount for grasping.
``hand_xml`` / ``mounted_hand_xml`` are their MJCF text.

Bodies and joints. Every body of ``hand.body_tree()`` with a joint becomes a body at its D-H frame
(``T`` of the tree = parent body <- this body at q = 0) carrying one hinge joint (axis ``0 0 1``) named
``hand.joint_names[i]`` with ``range`` = Table 2 (the wrist: [-60, 60] degrees, B's choice). Fixed bodies of the
tree (``palm``, ``{finger}_tip``) are kept: the palm as a body (it carries the palm geom), the fingertips folded
into their parent as sites ``thumb_tip`` .. ``little_tip`` at the tree's tip transform, so MuJoCo's
``site_xpos`` equals ``hand.fk(q).fingertips``.

Collision geometry (all MJX-supported types): a capsule along every link from its joint to the next joint (or
the fingertip), radius from :class:`MJCFConfig`; zero-length links (the abduction link between the base and the
first knuckle, the wrist link) get no geom and a small explicit inertia; the palm is ``palm_capsules`` (3)
overlapping capsules along the distal axis filling the box from the wrist to the knuckles (MCP joints) across
the palm breadth (a visual-only box of that size is drawn). Link masses follow from the geoms at ``density``.
So the hand is capsules only: MJX collides capsule-capsule, capsule-box, capsule-mesh, capsule-plane (all one
small function each) and needs neither box-box nor GJK/EPA mesh functions; no cylinders are used (MJX has no
cylinder-box pair).

Contact exclusions between neighbouring links: every geom-bearing body is excluded against its nearest
geom-bearing ancestor (parent links, the palm against each first phalanx across the zero-length abduction link,
the thumb metacarpal against the palm it sits in). Other hand-hand pairs (finger against finger, fingertip
against palm) collide in ``hand_spec`` with ``self_collision=True``; grasp validation prunes them away.

Actuators: the 22 steering gears. B's ``jaxhand.kinematics.hand`` docstring states the choice: the 21st DOF is the wrist
flexion joint and the 22nd gear is a second servo ganged on the same wrist axis. So there are 22 position
actuators: ``{prefix}wrist_a`` and ``{prefix}wrist_b`` both on joint ``wrist`` (each half the wrist gain and half
its torque limit, so together they act as one servo of twice the torque of either), then one per finger knuckle,
named as the joint. ``GEAR_JOINT`` ``[22]`` is each gear's index into ``q``: ``ctrl = q_target[GEAR_JOINT]``
(both wrist gears get the same target). Position actuators: force = kp (ctrl - q), clamped to ``forcerange``
(servo stall torque), ``ctrlrange`` = the joint range.

Arm mount (``mounted_hand_spec`` / ``add_hand(..., mount=True)``): a body ``{prefix}mount`` at the world origin
with three slide joints ``mount_x``, ``mount_y``, ``mount_z`` along the world axes followed by three hinges
``mount_yaw`` (z), ``mount_pitch`` (y), ``mount_roll`` (x) about the moving frame (intrinsic Z-Y-X), all at the
mount origin, then the hand base at ``hand.mount`` inside it. The hand base pose in the world is therefore
``Trans(x, y, z) Rot_z(yaw) Rot_y(pitch) Rot_x(roll) hand.mount`` (:func:`mount_pose`); :func:`mount_qpos`
inverts it from a position and quaternion. Six stiff position actuators ``{prefix}mount_*`` hold / drive the
mount; hand and mount bodies are gravity-compensated (``gravcomp`` 1) so the arm holds the hand without
steady-state sag, while the object still feels gravity. Mount qpos / ctrl come first in the model (indices
0..5), then the wrist and finger joints in ``q`` order.

Units: metres, radians, kilograms, N m. MuJoCo quaternions are (w, x, y, z).
"""
from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from jaxhand.world.spec_util import new_spec, rounded, rounded1

__all__ = ["MJCFConfig", "default_config", "HandMJCF", "add_hand", "hand_parts", "hand_spec", "hand_xml",
           "mounted_hand_spec", "mounted_hand_xml",
           "GEAR_JOINT", "NUM_GEARS", "MOUNT_JOINTS", "FINGERTIP_SITES", "mount_qpos", "mount_pose",
           "palm_frame", "gear_ctrl", "palm_points"]

NUM_GEARS = 22
GEAR_JOINT = np.array([0, 0] + list(range(1, 21)), dtype=np.int32)
"""``[22]`` index into ``q [21]`` of each steering gear (two gears on the wrist, one per finger knuckle)."""
MOUNT_JOINTS = ("mount_x", "mount_y", "mount_z", "mount_yaw", "mount_pitch", "mount_roll")
FINGERTIP_SITES = ("thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip")
_FINGERS = ("thumb", "index", "middle", "ring", "little")


@dataclasses.dataclass(frozen=True)
class MJCFConfig:
    """Physical parameters of the MJCF hand (defaults: an adult-sized servo hand).

    Attributes:
      finger_radius: capsule radii (m) of the (first, second, third) phalanx links of index..little; 8.5 mm
        proximal keeps a 2 mm gap between neighbouring fingers at their 19 mm knuckle spacing.
      thumb_radius: capsule radii (m) of the thumb's (metacarpal, proximal, distal) links.
      palm_half_thickness: half thickness (m) of the palm along the palm normal (z of the palm frame); also
        the radius of the palm capsules.
      palm_capsules: number of collision capsules along the distal axis that make the palm (spread evenly
        across its breadth, overlapping); a visual-only box of the same size is drawn. Capsules instead of one
        box: MJX then needs no box-box / box-mesh collision function (the heaviest to compile and run) and
        the palm shares the finger capsules' capsule-object function.
      palm_volar_offset: z (m, palm frame) of the palm box's centre; the knuckle axes lie at z = 0.
      palm_margin: extra half breadth (m) of the palm box beyond the outer knuckles.
      density: kg/m^3 of the link and palm geoms (their masses follow from the shapes).
      geomless_mass: kg of a link without geom (zero-length abduction / wrist links).
      friction: MuJoCo (sliding, torsional, rolling) friction of the hand geoms (rubber-like skin).
      condim: contact dimensionality of the hand geoms (3: sliding friction; objects may ask for more).
      armature: kg m^2 reflected rotor inertia of each finger / wrist joint (a geared servo; keeps the light
        phalanges stable at 5 ms steps).
      damping: N m s/rad joint damping of finger / wrist joints.
      finger_kp: N m/rad position gain of each finger gear.
      finger_force: N m stall torque (|forcerange|) of each finger gear (about a 10 kg cm hobby servo).
      wrist_kp: N m/rad gain of EACH of the two wrist gears.
      wrist_force: N m stall torque of EACH wrist gear.
      mount_kp: (N/m, N m/rad) gains of the mount's slide and hinge actuators.
      mount_damping: (N s/m, N m s/rad) damping of the mount's slide and hinge joints.
      mount_armature: (kg, kg m^2) armature of the mount's slide and hinge joints.
      mount_force: (N, N m) force / torque limits of the mount actuators.
      rgba: colour of the hand geoms.
    """

    finger_radius: tuple[float, float, float] = (0.0085, 0.0078, 0.007)
    thumb_radius: tuple[float, float, float] = (0.0105, 0.0095, 0.0085)
    palm_half_thickness: float = 0.0125
    palm_capsules: int = 3
    palm_volar_offset: float = -0.0015
    palm_margin: float = 0.0085
    density: float = 1000.0
    geomless_mass: float = 0.005
    friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)
    condim: int = 3
    armature: tuple[float, float] = (0.001, 0.01)
    damping: tuple[float, float] = (0.03, 0.3)
    finger_kp: float = 3.0
    finger_force: float = 1.0
    wrist_kp: float = 10.0
    wrist_force: float = 2.5
    mount_kp: tuple[float, float] = (2000.0, 300.0)
    mount_damping: tuple[float, float] = (80.0, 8.0)
    mount_armature: tuple[float, float] = (0.5, 0.02)
    mount_force: tuple[float, float] = (200.0, 50.0)
    rgba: tuple[float, float, float, float] = (0.85, 0.72, 0.62, 1.0)

    def __post_init__(self):
        for name in ("finger_radius", "thumb_radius"):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(r) and r > 0 for r in v):
                raise ValueError(f"{name} must be 3 positive radii in metres, got {v}")
        pos = ("palm_half_thickness", "density", "geomless_mass", "finger_kp", "finger_force", "wrist_kp",
               "wrist_force")
        for name in pos:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v}")
        if not isinstance(self.palm_capsules, int) or self.palm_capsules < 1:
            raise ValueError(f"palm_capsules must be a positive int, got {self.palm_capsules!r}")
        if self.condim not in (1, 3, 4, 6):
            raise ValueError(f"condim must be 1, 3, 4 or 6, got {self.condim}")
        for name in ("armature", "damping", "mount_kp", "mount_damping", "mount_armature", "mount_force"):
            v = getattr(self, name)
            if len(v) != 2 or not all(math.isfinite(x) and x >= 0 for x in v):
                raise ValueError(f"{name} must be 2 finite non-negative numbers, got {v}")


def default_config() -> MJCFConfig:
    """The documented defaults of :class:`MJCFConfig`."""
    return MJCFConfig()


@dataclasses.dataclass(frozen=True)
class HandMJCF:
    """Names of what :func:`add_hand` put into a model.

    Attributes:
      joint_names: hinge joint names in ``q`` order (21), prefixed.
      mount_joint_names: the 6 mount joint names (empty tuple without mount), prefixed.
      actuator_names: all actuator names in the order added (6 mount actuators first if ``mount``, then the 22
        gears).
      site_names: the 5 fingertip site names (thumb..little), prefixed.
      geom_names: collision geom names of the hand (palm first), prefixed.
      body_names: hand body names (base first), prefixed; with a mount, ``root`` is the mount body.
      root: name of the outermost body.
      gear_joint: ``[22]`` int32, :data:`GEAR_JOINT`.
    """

    joint_names: tuple
    mount_joint_names: tuple
    actuator_names: tuple
    site_names: tuple
    geom_names: tuple
    body_names: tuple
    root: str
    gear_joint: np.ndarray


# ------------------------------------------------------------------------------------------------------------
def _r(a) -> list:
    return rounded(a, 10)


def _r1(x) -> float:
    return rounded1(x, 10)


def _quat(R) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z), w >= 0 (Shepperd's method, float64)."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def _pose(T) -> tuple:
    """``(pos, quat)`` of a 4 x 4 transform, rounded to 10 digits."""
    T = np.asarray(T, np.float64)
    return _r(T[:3, 3]), _r(_quat(T[:3, :3]))


def _check_hand(hand):
    for attr in ("body_tree", "joint_names", "finger_names"):
        if not hasattr(hand, attr):
            raise TypeError(f"hand must be a jaxhand HandModel (missing .{attr}), got {type(hand).__name__}")
    if tuple(hand.finger_names) != _FINGERS:
        raise ValueError(f"hand.finger_names must be {_FINGERS}, got {tuple(hand.finger_names)}")
    if len(hand.joint_names) != 21:
        raise ValueError(f"hand must have 21 joints, got {len(hand.joint_names)}")


def _check_prefix(prefix: str):
    if not isinstance(prefix, str) or any(c in prefix for c in "\"'<>& \t\n"):
        raise ValueError(f"prefix must be a string without quotes, spaces or <>&, got {prefix!r}")


def _link_radius(cfg: MJCFConfig, finger: str, k: int) -> float:
    # k = knuckle index of the joint that moves the link (1 first, 2 second, 3 third)
    return (cfg.thumb_radius if finger == "thumb" else cfg.finger_radius)[k - 1]


def _palm_box(tree, cfg: MJCFConfig):
    """Palm box (centre [3], half sizes [3]) in the palm frame: from the wrist (x = 0) to the knuckle heads."""
    mcp = np.array([b["T"][:3, 3] for b in tree if b["parent"] is not None and b["parent"].endswith("palm")
                    and not b["name"].endswith("thumb_link0")])
    x_hi = mcp[:, 0].max()
    y_lo, y_hi = mcp[:, 1].min() - cfg.palm_margin, mcp[:, 1].max() + cfg.palm_margin
    centre = np.array([x_hi / 2, (y_lo + y_hi) / 2, cfg.palm_volar_offset])
    half = np.array([x_hi / 2, (y_hi - y_lo) / 2, cfg.palm_half_thickness])
    return centre, half


def _palm_capsules(tree, cfg: MJCFConfig):
    """Palm collision capsules [(p0 [3], p1 [3], radius)] in the palm frame, along the distal axis, spread
    across the palm box's breadth and overlapping."""
    centre, half = _palm_box(tree, cfg)
    r = cfg.palm_half_thickness
    n = cfg.palm_capsules
    x0, x1 = centre[0] - half[0] + r, centre[0] + half[0] - r
    span = max(half[1] - r, 0.0)
    ys = [centre[1]] if n == 1 else list(np.linspace(centre[1] - span, centre[1] + span, n))
    return [(np.array([x0, y, centre[2]]), np.array([x1, y, centre[2]]), r) for y in ys]


def palm_points(hand, config: MJCFConfig | None = None):
    """Palm collision capsule end points ``[2 * palm_capsules, 3]`` (palm frame, float64) and their radius:
    the lowest point of the palm over any orientation is among ``points - radius`` along the down axis."""
    cfg = default_config() if config is None else config
    caps = _palm_capsules(hand.body_tree(), cfg)
    return np.concatenate([[p0, p1] for p0, p1, _ in caps]), float(cfg.palm_half_thickness)


def add_hand(mjspec, hand, config: MJCFConfig | None = None, *, prefix: str = "", mount: bool = False,
             self_collision: bool = True, contype: int = 1, conaffinity: int = 1,
             gravcomp: bool | None = None, parent=None) -> HandMJCF:
    """Adds the hand to ``mjspec`` (see the module docstring for bodies, geoms, exclusions and gears): its body
    tree under ``parent`` (default the world body), its actuators (appended to the spec's) and, with
    ``self_collision``, its contact exclusions. Numbers are rounded to 10 significant digits.

    Args:
      mjspec: the ``mujoco.MjSpec`` to add to (angles in radians: ``compiler.degree`` False).
      hand: a ``jaxhand.kinematics.hand.HandModel`` (``paper_hand(side)``).
      config: physical parameters (:func:`default_config` if None).
      prefix: prepended to every name (body, joint, geom, site, actuator), e.g. ``"right_"`` for two hands.
        The fingertip sites are then ``{prefix}thumb_tip`` etc.
      mount: wrap the hand base in the 6-DOF arm mount (module docstring) with its 6 position actuators.
      self_collision: add the neighbouring-link exclusions (for models in which hand geoms collide with each
        other); with False none.
      contype, conaffinity: collision bitmasks of every hand geom (prune pairs for MJX through these).
      gravcomp: gravity-compensate the hand bodies (default: True with a mount, False without).
      parent: the ``mujoco.MjsBody`` the hand's root body goes into (default ``mjspec.worldbody``).

    Returns:
      :class:`HandMJCF`, the names of what was added.

    Raises:
      TypeError: ``hand`` is not a HandModel. ValueError: bad prefix or a hand with another finger layout.
    """
    _check_hand(hand)
    _check_prefix(prefix)
    cfg = default_config() if config is None else config
    if not isinstance(cfg, MJCFConfig):
        raise TypeError(f"config must be an MJCFConfig, got {type(cfg).__name__}")
    gravcomp = mount if gravcomp is None else bool(gravcomp)
    P = prefix
    tree = hand.body_tree(prefix=P)
    by_name = {b["name"]: b for b in tree}
    root = tree[0]
    if root["parent"] is not None:
        raise ValueError("body_tree must start with the hand base")
    parent = mjspec.worldbody if parent is None else parent
    mount_names: tuple = ()
    if mount:
        mount_names = tuple(P + n for n in MOUNT_JOINTS)
        parent = _add_mount(parent, mount_names, cfg, P, gravcomp)
    em = _BodyBuilder(hand, tree, cfg, P, contype, conaffinity, gravcomp)
    em.add(parent, root)
    if any(j is None for j in em.joint_names):
        raise ValueError("body_tree does not cover all 21 joints")
    site_names = tuple(f"{P}{f}_tip" for f in _FINGERS)
    for s in site_names:
        if s not in em.sites:
            raise ValueError(f"body_tree has no fingertip {s!r}")
    if self_collision:
        for b1, b2 in _excludes(tree, by_name, em.has_geom):
            mjspec.add_exclude(bodyname1=b1, bodyname2=b2)
    act_names = []
    if mount:
        act_names += _add_mount_servos(mjspec, mount_names, cfg)
    act_names += _add_gears(mjspec, tree, by_name, em.joint_names, cfg, P)
    root_name = f"{P}mount" if mount else root["name"]
    folded = set(site_names)          # fingertip bodies of the tree became sites
    body_names = tuple(([root_name] if mount else []) + [b["name"] for b in tree if b["name"] not in folded])
    return HandMJCF(joint_names=tuple(em.joint_names), mount_joint_names=mount_names,
                    actuator_names=tuple(act_names), site_names=site_names, geom_names=tuple(em.geom_names),
                    body_names=body_names, root=root_name, gear_joint=GEAR_JOINT.copy())


def hand_parts(hand, config: MJCFConfig | None = None, *, prefix: str = "", mount: bool = False,
               self_collision: bool = True, contype: int = 1, conaffinity: int = 1,
               gravcomp: bool | None = None) -> HandMJCF:
    """The :class:`HandMJCF` names :func:`add_hand` with these arguments gives (built into a scratch spec).

    Raises: as :func:`add_hand`."""
    return add_hand(new_spec("scratch", 0.002), hand, config, prefix=prefix, mount=mount,
                    self_collision=self_collision, contype=contype, conaffinity=conaffinity, gravcomp=gravcomp)


class _BodyBuilder:
    """Adds the hand's body tree from ``HandModel.body_tree`` to a spec, collecting the joint, geom and site
    names and which bodies carry geoms (for the exclusions)."""

    def __init__(self, hand, tree, cfg: MJCFConfig, prefix: str, contype: int, conaffinity: int, gravcomp: bool):
        self.hand, self.tree, self.cfg, self.P = hand, tree, cfg, prefix
        self.children: dict = {}
        for b in tree:
            self.children.setdefault(b["parent"], []).append(b)
        self.col = dict(contype=int(contype), conaffinity=int(conaffinity), condim=cfg.condim,
                        friction=_r(cfg.friction), density=_r1(cfg.density), rgba=_r(cfg.rgba))
        self.gravcomp = gravcomp
        self.geom_names: list[str] = []
        self.has_geom: dict = {}
        self.sites: dict = {}
        self.joint_names = [None] * 21

    def _joint(self, body, b) -> None:
        qi = b["q_index"]
        if b["joint"] != self.P + self.hand.joint_names[qi]:
            raise ValueError(f"body_tree joint {b['joint']!r} does not match joint_names[{qi}]")
        self.joint_names[qi] = b["joint"]
        lo, hi = b["range"]
        arm, fa = self.cfg.armature
        dmp, dw = self.cfg.damping
        is_wrist = qi == 0
        body.add_joint(name=b["joint"], type=mujoco.mjtJoint.mjJNT_HINGE, axis=_r(b["axis"]), range=_r([lo, hi]),
                       limited=mujoco.mjtLimited.mjLIMITED_TRUE, armature=_r1(fa if is_wrist else arm),
                       damping=_r1(dw if is_wrist else dmp))

    def _palm(self, body) -> bool:
        """The palm's collision capsules, visual box and site ``{prefix}palm``."""
        P, cfg, G = self.P, self.cfg, mujoco.mjtGeom
        centre, half = _palm_box(self.tree, cfg)
        for i, (p0, p1, r) in enumerate(_palm_capsules(self.tree, cfg)):
            gname = f"{P}palm_col{i}"
            body.add_geom(name=gname, type=G.mjGEOM_CAPSULE, fromto=_r(np.concatenate([p0, p1])),
                          size=[_r1(r), 0, 0], **self.col)
            self.geom_names.insert(i, gname)
        body.add_geom(name=f"{P}palm_vis", type=G.mjGEOM_BOX, pos=_r(centre), size=_r(half), contype=0,
                      conaffinity=0, group=1, mass=0.0, rgba=_r(cfg.rgba))
        self.sites[f"{P}palm"] = body.add_site(name=f"{P}palm", pos=_r(centre + [0, 0, half[2]]))
        self.sites[f"{P}palm"].size[0] = 0.004
        return True

    def _link(self, body, name: str, base_name: str, kids, tips) -> bool:
        """A finger link's capsule from its joint to the next joint (or fingertip); none for the first link."""
        finger, k = base_name.split("_link")
        k = int(k)
        nxt = kids[0]["T"][:3, 3] if kids else tips[0]["T"][:3, 3]
        if k < 1 or np.linalg.norm(nxt) <= 1e-6:
            return False
        gname = f"{name}_col"
        self.geom_names.append(gname)
        body.add_geom(name=gname, type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0.0, 0.0, 0.0] + _r(nxt),
                      size=[_r1(_link_radius(self.cfg, finger, k)), 0, 0], **self.col)
        return True

    def add(self, parent, b) -> None:
        """Adds tree node ``b`` and its subtree as a child body of ``parent``."""
        name = b["name"]
        pos, quat = _pose(b["T"])
        body = parent.add_body(name=name, pos=pos, quat=quat)
        if self.gravcomp:
            body.gravcomp = 1.0
        if b["joint"] is not None:
            self._joint(body, b)
        kids = self.children.get(name, [])
        # Fixed leaf children (fingertips) fold into this body as sites.
        tips = [c for c in kids if c["joint"] is None and c["name"].endswith("_tip") and c["name"] not in self.children]
        kids = [c for c in kids if c not in tips]
        base_name = name[len(self.P):]
        has_geom = False
        if base_name == "palm":
            has_geom = self._palm(body)
        elif base_name.split("_link")[0] in _FINGERS and "_link" in base_name:
            has_geom = self._link(body, name, base_name, kids, tips)
        self.has_geom[name] = has_geom
        if b["joint"] is not None and not has_geom:
            _set_inertia(body, self.cfg.geomless_mass)
        for t in tips:
            pos, quat = _pose(t["T"])
            site = body.add_site(name=t["name"], pos=pos, quat=quat, rgba=[1, 0, 0, 1])
            site.size[0] = 0.003
            self.sites[t["name"]] = t["name"]
        for c in kids:
            self.add(body, c)


def _set_inertia(body, mass: float) -> None:
    """An explicit inertia of ``mass`` kg at the body origin, diagonal ``mass * 1e-4`` kg m^2."""
    body.explicitinertial = True
    body.ipos, body.mass, body.inertia = [0.0, 0.0, 0.0], _r1(mass), _r([mass * 1e-4] * 3)


def _excludes(tree, by_name, has_geom) -> list:
    """Neighbouring links ``[(body1, body2)]``: each geom-bearing body against its nearest geom-bearing
    ancestor."""
    excludes = []
    for b in tree:
        if not has_geom.get(b["name"]):
            continue
        p = b["parent"]
        while p is not None and not has_geom.get(p):
            p = by_name[p]["parent"]
        if p is not None:
            excludes.append((p, b["name"]))
    return excludes


def _position(mjspec, name: str, joint: str, kp: float, fmax: float, ctrlrange=None) -> None:
    act = mjspec.add_actuator(name=name, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                              forcerange=[_r1(-fmax), _r1(fmax)])
    if ctrlrange is not None:
        act.ctrlrange = _r(ctrlrange)
    act.set_to_position(kp=_r1(kp))


def _add_gears(mjspec, tree, by_name, joint_names, cfg: MJCFConfig, P: str) -> list:
    """Adds the 22 gears (:data:`GEAR_JOINT`), position servos on their joints; returns their names."""
    act_names = []
    for g, qi in enumerate(GEAR_JOINT):
        jn = joint_names[qi]
        lo, hi = by_name[[b["name"] for b in tree if b["joint"] == jn][0]]["range"]
        if qi == 0:
            name = f"{P}wrist_{'ab'[g]}"
            kp, fmax = cfg.wrist_kp, cfg.wrist_force
        else:
            name, kp, fmax = jn, cfg.finger_kp, cfg.finger_force
        act_names.append(name)
        _position(mjspec, name, jn, kp, fmax, (lo, hi))
    return act_names


def _add_mount(parent, mount_names: tuple, cfg: MJCFConfig, P: str, gravcomp: bool):
    """Adds the 6-DOF arm mount body (at the parent's origin) and returns it (the hand base goes inside)."""
    (dl, dr), (al, ar) = cfg.mount_damping, cfg.mount_armature
    axes = ([1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1], [0, 1, 0], [1, 0, 0])
    body = parent.add_body(name=f"{P}mount", pos=[0, 0, 0])
    if gravcomp:
        body.gravcomp = 1.0
    _set_inertia(body, cfg.geomless_mass)
    J = mujoco.mjtJoint
    for i, (n, ax) in enumerate(zip(mount_names, axes)):
        lin = i < 3
        body.add_joint(name=n, type=J.mjJNT_SLIDE if lin else J.mjJNT_HINGE, axis=ax,
                       limited=mujoco.mjtLimited.mjLIMITED_FALSE, damping=_r1(dl if lin else dr),
                       armature=_r1(al if lin else ar))
    return body


def _add_mount_servos(mjspec, mount_names: tuple, cfg: MJCFConfig) -> list:
    """Adds the mount's 6 position actuators; returns their names."""
    (kpl, kpr), (fl, fr) = cfg.mount_kp, cfg.mount_force
    for i, n in enumerate(mount_names):
        lin = i < 3
        _position(mjspec, n, n, kpl if lin else kpr, fl if lin else fr)
    return list(mount_names)


def _standalone(hand, config, prefix: str, mount: bool, self_collision: bool, contype: int, conaffinity: int,
                model_name: str, timestep: float):
    if not (timestep > 0 and math.isfinite(timestep)):
        raise ValueError(f"timestep must be a positive number of seconds, got {timestep!r}")
    mjspec = new_spec(model_name, _r1(timestep))
    mjspec.worldbody.add_light(pos=[0, 0, 1.5], dir=[0, 0, -1])
    add_hand(mjspec, hand, config, prefix=prefix, mount=mount, self_collision=self_collision, contype=contype,
             conaffinity=conaffinity)
    return mjspec


def hand_spec(hand, config: MJCFConfig | None = None, *, prefix: str = "", self_collision: bool = True,
              timestep: float = 0.002):
    """Standalone ``mujoco.MjSpec`` of the hand, base fixed at ``hand.mount`` (world origin for ``paper_hand``),
    lit from 1.5 m above; implicitfast integrator, ``timestep`` seconds.

    Joints ``hand.joint_names`` with Table 2 ranges, fingertip sites ``thumb_tip``..``little_tip``, capsule/box
    collision geoms, neighbouring-link exclusions, 22 position actuators (``GEAR_JOINT``). MuJoCo's
    ``mj_kinematics`` of it reproduces ``hand.fk`` (sites = ``fk(q).fingertips``, joint body frames =
    ``fk(q).frames`` up to the rotation by ``q`` about the joint axis).

    Args:
      hand: ``HandModel``. config: :class:`MJCFConfig` (defaults if None). prefix: name prefix.
      self_collision: hand geoms collide with each other except neighbouring links (else no hand-hand pairs:
        conaffinity 0).
      timestep: seconds.

    Raises:
      TypeError / ValueError: as :func:`add_hand`; ValueError for a non-positive timestep.
    """
    ct, ca = (1, 1) if self_collision else (1, 0)
    return _standalone(hand, config, prefix, False, self_collision, ct, ca, f"{prefix}paper_hand_{hand.side}",
                       timestep)


def hand_xml(hand, config: MJCFConfig | None = None, *, prefix: str = "", self_collision: bool = True,
             timestep: float = 0.002) -> str:
    """MJCF text of :func:`hand_spec` (MuJoCo's writer: numbers to 6 significant digits; compile
    :func:`hand_spec` for the exact model)."""
    return hand_spec(hand, config, prefix=prefix, self_collision=self_collision, timestep=timestep).to_xml()


def mounted_hand_spec(hand, config: MJCFConfig | None = None, *, prefix: str = "", timestep: float = 0.002):
    """Standalone ``mujoco.MjSpec`` of the hand on the actuated 6-DOF arm mount (module docstring), no self
    collision (conaffinity 0), lit from 1.5 m above.

    qpos / ctrl layout: the 6 mount joints / actuators first (``MOUNT_JOINTS``), then the 21 hand joints and
    the 22 gears. Gravity-compensated.

    Raises:
      TypeError / ValueError: as :func:`add_hand`; ValueError for a non-positive timestep.
    """
    return _standalone(hand, config, prefix, True, False, 1, 0, f"{prefix}mounted_hand_{hand.side}", timestep)


def mounted_hand_xml(hand, config: MJCFConfig | None = None, *, prefix: str = "", timestep: float = 0.002) -> str:
    """MJCF text of :func:`mounted_hand_spec` (MuJoCo's writer: numbers to 6 significant digits)."""
    return mounted_hand_spec(hand, config, prefix=prefix, timestep=timestep).to_xml()


def gear_ctrl(q_target):
    """``[..., 21]`` joint targets -> ``[..., 22]`` gear controls (``q_target[..., GEAR_JOINT]``).

    Works on NumPy and JAX arrays. Raises ValueError when the last dim is not 21.
    """
    if q_target.shape[-1] != 21:
        raise ValueError(f"q_target must have shape [..., 21], got {tuple(q_target.shape)}")
    return q_target[..., GEAR_JOINT]


# ------------------------------------------------------------------------------------------------------------
# Mount pose <-> mount qpos (JAX, jit/vmap-able; float32 or float64 follows the input).
def mount_pose(qpos6):
    """Hand-mount pose in the world from the 6 mount joint values (before ``hand.mount``).

    Args:
      qpos6: ``[..., 6]`` (x, y, z metres, yaw, pitch, roll radians; intrinsic Z-Y-X).
    Returns:
      ``(pos [..., 3], R [..., 3, 3])`` with ``R = Rot_z(yaw) Rot_y(pitch) Rot_x(roll)``.
    """
    import jax.numpy as jnp

    q = jnp.asarray(qpos6)
    if q.shape[-1] != 6:
        raise ValueError(f"qpos6 must have shape [..., 6], got {tuple(q.shape)}")
    a, b, c = q[..., 3], q[..., 4], q[..., 5]
    ca, sa, cb, sb, cc, sc = jnp.cos(a), jnp.sin(a), jnp.cos(b), jnp.sin(b), jnp.cos(c), jnp.sin(c)
    R = jnp.stack([
        jnp.stack([ca * cb, ca * sb * sc - sa * cc, ca * sb * cc + sa * sc], -1),
        jnp.stack([sa * cb, sa * sb * sc + ca * cc, sa * sb * cc - ca * sc], -1),
        jnp.stack([-sb, cb * sc, cb * cc], -1)], -2)
    return q[..., :3], R


def mount_qpos(pos, quat):
    """The 6 mount joint values that put the mount frame at ``pos`` with orientation ``quat``.

    Args:
      pos: ``[..., 3]`` metres, world frame.
      quat: ``[..., 4]`` (w, x, y, z), normalized here (must be non-zero).
    Returns:
      ``[..., 6]`` (x, y, z, yaw, pitch, roll), pitch in [-pi/2, pi/2]; at pitch = +-pi/2 (gimbal lock) roll is
      set to 0 and yaw absorbs the rotation, which reproduces the same orientation.
    """
    import jax.numpy as jnp

    p = jnp.asarray(pos)
    qt = jnp.asarray(quat)
    if p.shape[-1] != 3 or qt.shape[-1] != 4:
        raise ValueError(f"pos must be [..., 3] and quat [..., 4], got {tuple(p.shape)}, {tuple(qt.shape)}")
    qt = qt / jnp.linalg.norm(qt, axis=-1, keepdims=True)
    w, x, y, z = qt[..., 0], qt[..., 1], qt[..., 2], qt[..., 3]
    r00 = 1 - 2 * (y * y + z * z)
    r10 = 2 * (x * y + w * z)
    r20 = 2 * (x * z - w * y)
    r21 = 2 * (y * z + w * x)
    r22 = 1 - 2 * (x * x + y * y)
    r01 = 2 * (x * y - w * z)
    r11 = 1 - 2 * (x * x + z * z)
    pitch = jnp.arcsin(jnp.clip(-r20, -1.0, 1.0))
    lock = jnp.abs(r20) > 1 - 1e-6
    yaw = jnp.where(lock, jnp.arctan2(-r01, r11), jnp.arctan2(r10, r00))
    roll = jnp.where(lock, 0.0, jnp.arctan2(r21, r22))
    lead = jnp.broadcast_shapes(p.shape[:-1], qt.shape[:-1])
    p = jnp.broadcast_to(p, lead + (3,))
    ang = jnp.broadcast_to(jnp.stack([yaw, pitch, roll], -1), lead + (3,))
    return jnp.concatenate([p, ang.astype(p.dtype)], -1)


def palm_frame(hand, config: MJCFConfig | None = None):
    """The palm box's volar face in the hand base frame at q = 0 (NumPy float64), for grasp planning.

    Returns:
      dict with ``centre`` [3] (centre of the palm's volar face), ``normal`` [3] (unit palm normal, volar:
      the direction the fingers flex toward), ``distal`` [3] (unit, wrist -> knuckles), ``lateral`` [3]
      (normal x distal), ``half`` [3] palm box half sizes (distal, lateral, normal), and ``T`` [4, 4]
      (base <- palm frame with axes (distal, lateral, normal) at ``centre``).

    Raises:
      TypeError / ValueError: as :func:`hand_parts`.
    """
    _check_hand(hand)
    cfg = default_config() if config is None else config
    tree = hand.body_tree()
    by = {b["name"]: b for b in tree}
    # base <- palm at q = 0
    T = np.eye(4)
    chain = []
    n = "palm"
    while n is not None:
        chain.append(by[n]["T"])
        n = by[n]["parent"]
    for M in reversed(chain):
        T = T @ M
    T = np.linalg.inv(np.asarray(hand.mount, np.float64)) @ T
    centre, half = _palm_box(tree, cfg)
    R = T[:3, :3]
    c = T[:3, :3] @ (centre + np.array([0, 0, half[2]])) + T[:3, 3]
    distal, lateral, normal = R[:, 0], R[:, 1], R[:, 2]
    Tp = np.eye(4)
    Tp[:3, :3] = np.stack([distal, lateral, normal], 1)
    Tp[:3, 3] = c
    return dict(centre=c, normal=normal, distal=distal, lateral=lateral, half=half, T=Tp)
