"""Tabletop world for the simulated robot: table, floor, lights, randomized objects, a Kinect v2-like RGB-D
camera and optionally a hand on an actuated 6-DoF wrist mount; offscreen rendering of colour, depth and
per-object segmentation.

World frame: z up, the floor at z = 0, the table centred on the z axis with its top at
``SceneConfig.table_height``. The robot (and the camera on its head) stands on the -y side looking along +y.

Rendering uses ``mujoco.Renderer``; set ``MUJOCO_GL=egl`` before importing mujoco (it runs with Mesa's
llvmpipe on CPU-only machines, and on GPUs). Object geoms: collision in group 3 (hidden), visual in group 2
(rendered), see :mod:`jaxhand.world.objects`. Distractors (:mod:`jaxhand.world.distractors`) are fixed geoms in
group 2 that collide and render but belong to no object: the segmentation labels them background.

What the sampler varies and within which ranges: ``SceneConfig`` (objects, placements, lights' number),
``CameraConfig`` (the camera's distance, elevation, azimuth and aim), ``SceneConfig.randomization``
(:class:`jaxhand.world.randomization.Randomization`: colours, textures, lights, distractors). Presets:
:data:`WORLDS`.
"""
from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from jaxhand.world import camera as cam
from jaxhand.world import randomization as rnd
from jaxhand.world.distractors import Distractor, add_distractor, sample_distractors
from jaxhand.world.objects import (
    CLASSES,
    N_SIDES,
    ObjectSpec,
    add_object,
    object_half_extents,
    object_rest_z,
    sample_object,
)
from jaxhand.world.randomization import Appearance, Randomization, sample_appearance
from jaxhand.world.spec_util import new_spec, rounded, rounded1

CAMERA_NAME = "kinect"
HAND_PREFIX = "hand/"
ARM_JOINTS = ("arm_x", "arm_y", "arm_z", "arm_yaw", "arm_pitch", "arm_roll")
"""Joints of the wrist mount, in qpos order: slides along world x, y, z (metres, relative to the mount's
base), then hinges about z, y, x (radians; applied in that order, i.e. R = Rz(yaw) Ry(pitch) Rx(roll))."""

# Segmentation labels besides object indices (>= 0).
SEG_BACKGROUND = -1
SEG_HAND = -2


@dataclasses.dataclass
class CameraConfig:
    """Kinect v2-like RGB-D camera and its randomized placement.

    Attributes:
      height, width: image size (pixels); 424 x 512 is the Kinect v2 depth sensor, smaller sizes keep the
        field of view.
      fovy_deg: vertical field of view (degrees); 60 as the Kinect v2 depth camera (square pixels give a 69.8
        degree horizontal FOV against its 70.6).
      distance: range (metres) of the camera's distance to the point it looks at on the table.
      elevation_deg: range of the viewing direction's angle below the horizontal.
      azimuth_deg: range of the camera's angle around the vertical, 0 = straight from the -y side.
      target_jitter: the look-at point is uniform in +-this (metres) around the objects' mean position on
        the table, in x and y.
      znear, zfar: clip planes (metres). max_range: depth beyond it reads 0, like the Kinect's 4.5 m.
    """

    height: int = cam.KINECT_V2_DEPTH_HW[0]
    width: int = cam.KINECT_V2_DEPTH_HW[1]
    fovy_deg: float = cam.KINECT_V2_DEPTH_FOV_DEG[1]
    distance: tuple[float, float] = (0.5, 0.8)
    elevation_deg: tuple[float, float] = (35.0, 70.0)
    azimuth_deg: tuple[float, float] = (-35.0, 35.0)
    target_jitter: float = 0.05
    znear: float = 0.05
    zfar: float = 8.0
    max_range: float = cam.KINECT_V2_RANGE_M[1]

    def intrinsics(self) -> cam.Intrinsics:
        return cam.Intrinsics.from_fovy(math.radians(self.fovy_deg), self.height, self.width)


@dataclasses.dataclass
class SceneConfig:
    """Randomized tabletop scene.

    Attributes:
      camera: CameraConfig.
      table_height: table top z (metres). table_half_size: (x, y) half sizes of the top (metres).
      workspace_half: (x, y) half sizes (metres) of the table-centred region where object centres go.
      num_objects: inclusive (min, max) objects per scene.
      kinds: object kinds to draw from (uniformly).
      p_touch: probability that an object is placed touching an earlier one.
      p_occlude: probability that an object is placed just behind or in front of an earlier one along the
        camera's view (partial occlusion); otherwise placement is uniform without overlap.
      max_tries: placement attempts per object before it is dropped.
      num_lights: inclusive (min, max) extra lights. shadows: lights cast shadows.
      arm_base: world position (metres) of the wrist mount's base (used when a hand is attached).
      randomization: ranges of the looks and the distractors (:class:`jaxhand.world.randomization.Randomization`).
    """

    camera: CameraConfig = dataclasses.field(default_factory=CameraConfig)
    table_height: float = 0.75
    table_half_size: tuple[float, float] = (0.5, 0.4)
    workspace_half: tuple[float, float] = (0.25, 0.18)
    num_objects: tuple[int, int] = (2, 6)
    kinds: tuple[str, ...] = CLASSES
    p_touch: float = 0.35
    p_occlude: float = 0.3
    max_tries: int = 60
    num_lights: tuple[int, int] = (1, 3)
    shadows: bool = True
    arm_base: tuple[float, float, float] = (0.0, -0.45, 1.1)
    randomization: Randomization = dataclasses.field(default_factory=Randomization)

    def validate(self) -> None:
        """Raises ValueError on inconsistent settings."""
        lo, hi = self.num_objects
        if not (0 <= lo <= hi):
            raise ValueError(f"num_objects must be 0 <= min <= max, got {self.num_objects}")
        for k in self.kinds:
            if k not in CLASSES:
                raise ValueError(f"unknown object kind {k!r} in kinds")
        if not self.kinds and hi > 0:
            raise ValueError("kinds is empty")
        if not (0 <= self.p_touch and 0 <= self.p_occlude and self.p_touch + self.p_occlude <= 1):
            raise ValueError(f"p_touch and p_occlude must be >= 0 and sum to <= 1, got {self.p_touch}, {self.p_occlude}")
        if any(w > t for w, t in zip(self.workspace_half, self.table_half_size)):
            raise ValueError("workspace_half must lie inside table_half_size")
        c = self.camera
        if c.height <= 0 or c.width <= 0:
            raise ValueError(f"camera size must be positive, got {c.height}x{c.width}")
        if not (0 < c.znear < c.zfar):
            raise ValueError(f"need 0 < znear < zfar, got {c.znear}, {c.zfar}")
        lo, hi = self.num_lights
        if not (int(lo) == lo and int(hi) == hi and 0 <= lo <= hi):
            raise ValueError(f"num_lights must be integers 0 <= min <= max, got {self.num_lights}")
        if not isinstance(self.randomization, Randomization):
            raise ValueError(f"randomization must be a Randomization, got {type(self.randomization).__name__}")
        self.randomization.validate()


def default_config() -> SceneConfig:
    """Default scene: Kinect v2 resolution 424 x 512, 2 to 6 objects of all kinds."""
    return SceneConfig()


def small_config(height: int = 96, width: int = 128) -> SceneConfig:
    """Preset for tests and previews: small images, otherwise the defaults."""
    return SceneConfig(camera=CameraConfig(height=height, width=width))


def randomized_config() -> SceneConfig:
    """The randomized world for training a detector: the default scene's objects, placements and camera ranges,
    1 to 4 lights, and the looks and distractors of :data:`jaxhand.world.randomization.RANDOMIZED`."""
    return SceneConfig(num_lights=(1, 4), randomization=rnd.RANDOMIZED)


WORLDS = {"default": default_config, "randomized": randomized_config}
"""Named scene presets (``render-dataset --world``): name -> function returning a SceneConfig."""


def world_config(name: str) -> SceneConfig:
    """The SceneConfig of the preset ``name`` (:data:`WORLDS`). Raises ValueError for an unknown name."""
    if name not in WORLDS:
        raise ValueError(f"unknown world {name!r}; expected one of {sorted(WORLDS)}")
    return WORLDS[name]()


@dataclasses.dataclass(frozen=True)
class PlacedObject:
    """An object in a scene: ``name`` (MJCF body name), ``spec``, world ``pos`` [3] of the body origin
    (metres) and ``yaw`` (radians about world z; the object is upright)."""

    name: str
    spec: ObjectSpec
    pos: tuple[float, float, float]
    yaw: float

    @property
    def quat(self) -> tuple[float, float, float, float]:
        """MuJoCo (w, x, y, z) quaternion of the yaw."""
        return (math.cos(self.yaw / 2), 0.0, 0.0, math.sin(self.yaw / 2))

    @property
    def category(self) -> int:
        """Index of the kind in :data:`jaxhand.world.objects.CLASSES`."""
        return CLASSES.index(self.spec.kind)


@dataclasses.dataclass(frozen=True)
class Scene:
    """A sampled scene: everything needed to build and render it.

    Attributes:
      objects: placed objects; segmentation label i is ``objects[i]``.
      camera_pose: T_world_cam [4, 4] float64, OpenCV camera axes.
      intrinsics: camera intrinsics.
      table_z: table top height (metres).
      appearance: looks.
      config: the SceneConfig used.
      hand_xml: optional hand attached to the wrist mount: standalone MJCF text or a ``mujoco.MjSpec`` (e.g.
        ``jaxhand.world.mjcf.hand_spec(hand)``; the exact model, where MJCF text holds 6 digits).
      arm_qpos: [6] wrist mount joint values (see :data:`ARM_JOINTS`) used when a hand is attached.
      distractors: shapes on the table that are no object (:mod:`jaxhand.world.distractors`): rendered and
        colliding, labelled background.
    """

    objects: tuple[PlacedObject, ...]
    camera_pose: np.ndarray
    intrinsics: cam.Intrinsics
    table_z: float
    appearance: Appearance
    config: SceneConfig
    hand_xml: str | mujoco.MjSpec | None = None
    arm_qpos: tuple[float, ...] = (0.0,) * 6
    distractors: tuple[Distractor, ...] = ()

    @property
    def xml(self) -> str:
        """MJCF of the world without the hand (the wrist mount is included when a hand is attached)."""
        return scene_xml(self)


# ----------------------------------------------------------------------------------------------------------
# Sampling


def _support(obj: PlacedObject, direction: np.ndarray) -> float:
    """Extent (metres) of the object's footprint from its centre along a unit horizontal direction."""
    s = obj.spec
    e = object_half_extents(s)
    ang = math.atan2(direction[1], direction[0]) - obj.yaw
    if s.kind == "cube":
        return float(e[0] * (abs(math.cos(ang)) + abs(math.sin(ang))))
    # Revolved shapes collide as N-gon hulls circumscribing their circle: up to r / cos(pi / N) out (with
    # N = N_SIDES, an upper bound for a bottle's finer hull; kept so the scenes of every seed stay as drawn).
    r = float(e[0]) if s.kind == "ball" else float(e[0]) / math.cos(math.pi / N_SIDES)
    if s.kind == "cup" and math.cos(ang) > math.cos(math.radians(70)):
        return float(object_half_extents(s, visual=True)[0])  # handle side
    return r


def _radius(spec: ObjectSpec) -> float:
    """Circumscribed footprint radius (metres) of collision and visual geometry (a cup's handle)."""
    e = object_half_extents(spec, visual=True)
    if spec.kind == "cube":
        return float(math.hypot(e[0], e[1]))
    if spec.kind == "ball":
        return float(e[0])
    return float(max(e[0], e[1] / math.cos(math.pi / N_SIDES)))


def _u(rng, lo_hi):
    return float(rng.uniform(lo_hi[0], lo_hi[1]))


def _sample_view(rng: np.random.Generator, cfg: SceneConfig) -> tuple[float, float, float]:
    c = cfg.camera
    return _u(rng, c.distance), math.radians(_u(rng, c.elevation_deg)), math.radians(_u(rng, c.azimuth_deg))


def _view_dir(az: float) -> np.ndarray:
    """Unit horizontal direction the camera looks along at azimuth ``az``."""
    return np.array([-math.sin(az), math.cos(az)])


def _camera_pose(rng: np.random.Generator, cfg: SceneConfig, view, objs) -> np.ndarray:
    dist, el, az = view
    j = cfg.camera.target_jitter
    centre = np.mean([o.pos[:2] for o in objs], axis=0) if objs else np.zeros(2)
    target = np.array([centre[0] + rng.uniform(-j, j), centre[1] + rng.uniform(-j, j), cfg.table_height + 0.03])
    eye = target + dist * np.array([math.cos(el) * math.sin(az), -math.cos(el) * math.cos(az), math.sin(el)])
    return cam.look_at(eye, target)


def _place_objects(rng: np.random.Generator, cfg: SceneConfig, view_dir: np.ndarray) -> list[PlacedObject]:
    n = int(rng.integers(cfg.num_objects[0], cfg.num_objects[1] + 1))
    wx, wy = cfg.workspace_half
    r = cfg.randomization
    placed: list[PlacedObject] = []
    for i in range(n):
        spec = sample_object(cfg.kinds[int(rng.integers(len(cfg.kinds)))], rng, colour_jitter=r.object_colour_jitter,
                             p_random_colour=r.p_object_random_colour, texture_p=r.object_texture_p)
        mode = rng.choice(3, p=(cfg.p_touch, cfg.p_occlude, 1 - cfg.p_touch - cfg.p_occlude)) if placed else 2
        for _ in range(cfg.max_tries):
            yaw = _u(rng, (-math.pi, math.pi))
            nb = placed[int(rng.integers(len(placed)))] if placed else None
            if mode == 0:  # touching nb
                if nb.spec.kind == "cube":
                    a = nb.yaw + 0.5 * math.pi * int(rng.integers(4))
                else:
                    a = _u(rng, (-math.pi, math.pi))
                d = np.array([math.cos(a), math.sin(a)])
                # Face a cube's side, and a cup's handle, away from the neighbour.
                if spec.kind in ("cube", "cup"):
                    yaw = a
                probe = PlacedObject("probe", spec, (0.0, 0.0, 0.0), yaw)
                dist = _support(nb, d) + _support(probe, -d) + _u(rng, (0.0005, 0.003))
                xy = np.asarray(nb.pos[:2]) + dist * d
                skip = nb
            elif mode == 1:  # behind or in front of nb along the camera's view, shifted sideways
                side = np.array([-view_dir[1], view_dir[0]])
                sgn = 1.0 if rng.random() < 0.6 else -1.0
                rr = _radius(nb.spec) + _radius(spec)
                along = rr + _u(rng, (0.002, 0.04))
                lateral = _u(rng, (-0.6, 0.6)) * rr
                xy = np.asarray(nb.pos[:2]) + sgn * along * view_dir + lateral * side
                skip = None
            else:
                xy = np.array([_u(rng, (-wx, wx)), _u(rng, (-wy, wy))])
                skip = None
            if abs(xy[0]) > wx + 0.05 or abs(xy[1]) > wy + 0.05:
                continue
            r_new = _radius(spec)
            if any(o is not skip and np.hypot(*(xy - np.asarray(o.pos[:2]))) < r_new + _radius(o.spec) + 0.002
                   for o in placed):
                continue
            if skip is not None:
                # The touching pair must not overlap either (cubes placed off their face normals).
                probe = PlacedObject("probe", spec, (xy[0], xy[1], 0.0), yaw)
                d = (xy - np.asarray(nb.pos[:2])) / max(np.linalg.norm(xy - np.asarray(nb.pos[:2])), 1e-9)
                if np.linalg.norm(xy - np.asarray(nb.pos[:2])) < _support(nb, d) + _support(probe, -d):
                    continue
            z = object_rest_z(spec, cfg.table_height)
            placed.append(PlacedObject(f"obj{len(placed)}", spec, (float(xy[0]), float(xy[1]), float(z)), float(yaw)))
            break
    return placed


def sample_scene(rng: np.random.Generator, cfg: SceneConfig | None = None, *, hand_xml=None,
                 arm_qpos=None) -> Scene:
    """Draws a random scene (objects, camera, looks, distractors) from ``rng``.

    Args:
      rng: NumPy generator; the scene is a deterministic function of its state.
      cfg: SceneConfig (``default_config()`` if None).
      hand_xml: optional hand to attach to the wrist mount: standalone MJCF text or a ``mujoco.MjSpec`` (e.g.
        ``jaxhand.world.mjcf.hand_spec(hand)``).
      arm_qpos: optional [6] wrist mount pose (:data:`ARM_JOINTS`); random above the table if None.

    Returns: Scene. Raises: ValueError on a bad config; TypeError if rng is not a Generator.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    cfg = default_config() if cfg is None else cfg
    cfg.validate()
    view = _sample_view(rng, cfg)
    objs = _place_objects(rng, cfg, _view_dir(view[2]))
    T = _camera_pose(rng, cfg, view, objs)
    app = sample_appearance(rng, cfg)
    distractors = sample_distractors(rng, cfg.randomization, cfg.table_height, cfg.table_half_size,
                                     cfg.workspace_half, [(o.pos[:2], _radius(o.spec)) for o in objs], cfg.max_tries)
    if arm_qpos is None:
        base = np.asarray(cfg.arm_base)
        goal = np.array([_u(rng, (-0.25, 0.25)), _u(rng, (-0.15, 0.2)), cfg.table_height + _u(rng, (0.15, 0.3))])
        arm_qpos = (*(goal - base).tolist(), _u(rng, (-0.6, 0.6)), _u(rng, (0.6, 1.3)), _u(rng, (-0.4, 0.4)))
    arm = tuple(float(v) for v in np.asarray(arm_qpos, dtype=np.float64).reshape(-1))
    if len(arm) != 6 or not all(math.isfinite(v) for v in arm):
        raise ValueError(f"arm_qpos must be 6 finite numbers, got {arm_qpos!r}")
    return Scene(objects=tuple(objs), camera_pose=T, intrinsics=cfg.camera.intrinsics(),
                 table_z=cfg.table_height, appearance=app, config=cfg, hand_xml=hand_xml, arm_qpos=arm,
                 distractors=distractors)


def make_scene(objects, camera_pose, cfg: SceneConfig | None = None, *, appearance: Appearance | None = None,
               hand_xml=None, arm_qpos=(0.0,) * 6, distractors=()) -> Scene:
    """A scene with given objects (PlacedObject sequence), T_world_cam [4, 4] (OpenCV axes) and optional
    distractors (:class:`jaxhand.world.distractors.Distractor` sequence), e.g. for tests or a fixed demo. Looks
    default to a plain grey table and one light.
    Raises ValueError on duplicate object or distractor names or a bad pose."""
    cfg = default_config() if cfg is None else cfg
    cfg.validate()
    objects = tuple(objects)
    distractors = tuple(distractors)
    names = [o.name for o in objects] + [d.name for d in distractors]
    if len(set(names)) != len(names):
        raise ValueError(f"object and distractor names must be unique, got {names}")
    T = np.asarray(camera_pose, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"camera_pose must be a finite [4, 4], got shape {T.shape}")
    if appearance is None:
        appearance = Appearance(table_rgb=(0.6, 0.6, 0.62), table_rgb2=(0.5, 0.5, 0.5), table_texture="none",
                                floor_rgb=(0.3, 0.3, 0.3), floor_rgb2=(0.2, 0.2, 0.2), wall_rgb=(0.8, 0.8, 0.8),
                                lights=(((0.3, -0.6, 2.5), (-0.1, 0.25, -0.96), 0.6),), ambient=0.3, headlight=0.3)
    return Scene(objects=objects, camera_pose=T, intrinsics=cfg.camera.intrinsics(), table_z=cfg.table_height,
                 appearance=appearance, config=cfg, hand_xml=hand_xml,
                 arm_qpos=tuple(float(v) for v in arm_qpos), distractors=distractors)


# ----------------------------------------------------------------------------------------------------------
# MjSpec builders


def _add_surface_texture(mjspec, name: str, kind: str, rgb1, rgb2, size: int = 256) -> None:
    """A 2-D texture ``name`` of a table or floor: one of :data:`jaxhand.world.objects.TEXTURES` ("none" is a flat
    8 x 8 texture of ``rgb1``, "noise" ``rgb2`` speckles (20 %) on it), ``size`` x ``size`` texels."""
    B = mujoco.mjtBuiltin
    tex = mjspec.add_texture(name=name, type=mujoco.mjtTexture.mjTEXTURE_2D, rgb1=rounded(rgb1, 9), width=size,
                             height=size)
    if kind == "none":
        tex.builtin, tex.rgb2, tex.width, tex.height = B.mjBUILTIN_FLAT, rounded(rgb1, 9), 8, 8
    elif kind == "noise":
        tex.builtin, tex.rgb2 = B.mjBUILTIN_FLAT, rounded(rgb1, 9)
        tex.mark, tex.markrgb, tex.random = mujoco.mjtMark.mjMARK_RANDOM, rounded(rgb2, 9), 0.2
    else:
        tex.builtin = {"checker": B.mjBUILTIN_CHECKER, "gradient": B.mjBUILTIN_GRADIENT}[kind]
        tex.rgb2 = rounded(rgb2, 9)


def _add_material(mjspec, name: str, texture: str | None = None, **attrs):
    mat = mjspec.add_material(name=name, **attrs)
    if texture is not None:
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = texture
    return mat


def add_room(mjspec, app: Appearance) -> None:
    """Adds the skybox, the floor (an 8 m x 8 m plane at z = 0, material ``floor_mat``) and the wall behind the
    table (8 m wide, 3 m high, at y = 2.5 m; visual only, ``wall_mat``) in the colours and textures of ``app``.
    Also adds the table's texture and material (``table_tex``, ``table_mat``, 3 x 3 repeats) for
    :func:`add_table`."""
    wall = rounded(app.wall_rgb, 9)
    mjspec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                       rgb1=wall, rgb2=rounded(np.asarray(app.wall_rgb) * 0.6, 9), width=64, height=64)
    _add_surface_texture(mjspec, "table_tex", app.table_texture, app.table_rgb, app.table_rgb2)
    _add_material(mjspec, "table_mat", "table_tex", texrepeat=[3, 3], specular=0.2, shininess=0.2)
    _add_surface_texture(mjspec, "floor_tex", app.floor_texture, app.floor_rgb, app.floor_rgb2, size=128)
    _add_material(mjspec, "floor_mat", "floor_tex", texrepeat=[8, 8], specular=0.05)
    _add_material(mjspec, "wall_mat", rgba=wall + [1.0], specular=0.0)
    G, wb = mujoco.mjtGeom, mjspec.worldbody
    wb.add_geom(name="floor", type=G.mjGEOM_PLANE, size=[4, 4, 0.1], material="floor_mat")
    wb.add_geom(name="wall", type=G.mjGEOM_BOX, size=[4, 0.02, 1.5], pos=[0, 2.5, 1.5], material="wall_mat",
                contype=0, conaffinity=0)


def add_table(mjspec, table_z: float, half_size, thickness: float = 0.02) -> None:
    """Adds the table under the world body: the top ``table_top`` (a box of half sizes ``half_size`` (x, y) and
    ``thickness`` (z), metres, its top face at ``table_z``) and four visual legs ``table_leg0..3`` (5 cm square,
    5 cm in from the corners), all of material ``table_mat``. Sizes rounded to 6 significant digits."""
    G, wb, r6 = mujoco.mjtGeom, mjspec.worldbody, (lambda x: rounded1(x, 6))
    hx, hy = half_size
    th = thickness
    wb.add_geom(name="table_top", type=G.mjGEOM_BOX, size=[r6(hx), r6(hy), r6(th)], pos=[0, 0, r6(table_z - th)],
                material="table_mat")
    leg = r6((table_z - 2 * th) / 2)
    for k, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        wb.add_geom(name=f"table_leg{k}", type=G.mjGEOM_BOX, size=[0.025, 0.025, leg],
                    pos=[r6(sx * (hx - 0.05)), r6(sy * (hy - 0.05)), leg], material="table_mat", contype=0,
                    conaffinity=0)


def add_lights(mjspec, app: Appearance, shadows: bool) -> None:
    """Adds the lights ``light0..`` of ``app`` (position, direction (metres, world), diffuse intensity times its
    colour; specular 0.1) under the world body, casting shadows if ``shadows``."""
    tints = app.light_rgb or ((1.0, 1.0, 1.0),) * len(app.lights)
    for i, ((p, d, df), rgb) in enumerate(zip(app.lights, tints)):
        mjspec.worldbody.add_light(name=f"light{i}", pos=rounded(p, 9), dir=rounded(d, 9),
                                   diffuse=rounded([df * k for k in rgb], 9), specular=[0.1, 0.1, 0.1],
                                   castshadow=bool(shadows))


def add_camera(mjspec, T_world_cam, fovy_deg: float) -> None:
    """Adds the camera :data:`CAMERA_NAME` under the world body at ``T_world_cam`` ([4, 4], OpenCV axes) with a
    vertical field of view of ``fovy_deg`` degrees."""
    T = np.asarray(T_world_cam, np.float64)
    c = mjspec.worldbody.add_camera(name=CAMERA_NAME, pos=rounded(T[:3, 3], 9), fovy=rounded1(fovy_deg, 6))
    c.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    c.alt.xyaxes = rounded(cam.mujoco_xyaxes(T), 9)


def add_arm_mount(mjspec, base) -> None:
    """Adds the 6-DoF wrist mount ``arm_mount`` at ``base`` (metres, world): one body with the slides and hinges
    :data:`ARM_JOINTS` (slides within +-1 m, damping 50 N s/m; hinges within +-3.1416 rad, damping 5 N m s/rad),
    1 kg, gravity-compensated, a visual forearm capsule and the site ``arm_wrist_site`` where a hand attaches;
    and its position servos ``{joint}_servo`` (kp 2000 N/m, 300 N m/rad, unlimited controls)."""
    G, J = mujoco.mjtGeom, mujoco.mjtJoint
    axes = ([1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1], [0, 1, 0], [1, 0, 0])
    body = mjspec.worldbody.add_body(name="arm_mount", pos=rounded(base, 9), gravcomp=1.0)
    for i, (n, a) in enumerate(zip(ARM_JOINTS, axes)):
        slide = i < 3
        body.add_joint(name=n, type=J.mjJNT_SLIDE if slide else J.mjJNT_HINGE, axis=a,
                       range=[-1, 1] if slide else [-3.1416, 3.1416], damping=50 if slide else 5)
    body.explicitinertial = True
    body.ipos, body.mass, body.inertia = [0, 0, 0], 1.0, [0.01, 0.01, 0.01]
    body.add_geom(name="arm_forearm", type=G.mjGEOM_CAPSULE, fromto=[0, 0, 0, -0.22, 0, 0], size=[0.03, 0, 0],
                  contype=0, conaffinity=0, group=1, rgba=[0.25, 0.25, 0.28, 1], mass=0.0)
    body.add_site(name="arm_wrist_site", pos=[0, 0, 0], group=5).size[0] = 0.005
    for n, kp in zip(ARM_JOINTS, (2000, 2000, 2000, 300, 300, 300)):
        act = mjspec.add_actuator(name=f"{n}_servo", target=n, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                                  ctrllimited=mujoco.mjtLimited.mjLIMITED_FALSE)
        act.set_to_position(kp=kp)


def world_spec(scene: Scene) -> mujoco.MjSpec:
    """The scene's world as a ``mujoco.MjSpec`` without the hand (:func:`scene_spec` attaches it): room,
    table, lights, camera, the wrist mount (when a hand is attached), objects, distractors. Render settings: the
    offscreen buffer at least 640 x 480 and the camera size, clip planes ``znear`` / ``zfar`` of the camera
    config, 2048-texel shadow maps, the appearance's ambient and headlight."""
    cfg, app, c = scene.config, scene.appearance, scene.config.camera
    tz = scene.table_z
    extent = 2.0
    mjspec = new_spec("tabletop", 0.002)
    mjspec.stat.extent = extent
    mjspec.stat.center = [0, 0, rounded1(tz, 6)]
    v = mjspec.visual
    v.global_.offwidth, v.global_.offheight = max(c.width, 640), max(c.height, 480)
    v.map.znear, v.map.zfar = rounded1(c.znear / extent, 6), rounded1(c.zfar / extent, 6)
    v.quality.shadowsize = 2048
    v.headlight.ambient = rounded([app.ambient] * 3, 9)
    v.headlight.diffuse = rounded([app.headlight] * 3, 9)
    v.headlight.specular = [0.05, 0.05, 0.05]
    add_lights(mjspec, app, cfg.shadows)
    add_room(mjspec, app)
    add_table(mjspec, tz, cfg.table_half_size)
    add_camera(mjspec, scene.camera_pose, c.fovy_deg)
    if scene.hand_xml is not None:
        add_arm_mount(mjspec, cfg.arm_base)
    for o in scene.objects:
        add_object(mjspec, o.spec, o.name, o.pos, o.quat)
    for d in scene.distractors:
        add_distractor(mjspec, d)
    return mjspec


def scene_xml(scene: Scene) -> str:
    """MJCF text of :func:`world_spec`, the world without the hand (MuJoCo's writer: numbers to 6 significant
    digits)."""
    return world_spec(scene).to_xml()


def scene_spec(scene: Scene) -> mujoco.MjSpec:
    """The whole scene as a ``mujoco.MjSpec``: :func:`world_spec` with ``scene.hand_xml`` (if any: MJCF text or a
    ``mujoco.MjSpec``, which is copied) attached to the wrist mount under the name prefix :data:`HAND_PREFIX`:
    the hand's worldbody children go to the mount's site ``arm_wrist_site`` with their own poses, so the hand's
    base frame is the wrist frame; its bodies are gravity-compensated.

    Raises: ValueError if the hand MJCF does not parse."""
    spec = world_spec(scene)
    if scene.hand_xml is None:
        return spec
    if isinstance(scene.hand_xml, mujoco.MjSpec):
        hand = scene.hand_xml.copy()
    else:
        try:
            hand = mujoco.MjSpec.from_string(scene.hand_xml)
        except Exception as e:  # MuJoCo raises ValueError-like errors of its own types
            raise ValueError(f"hand_xml does not parse: {e}") from e
    site = spec.site("arm_wrist_site")
    spec.attach(hand, prefix=HAND_PREFIX, site=site)
    for b in spec.bodies:
        if b.name.startswith(HAND_PREFIX):
            b.gravcomp = 1.0
    return spec


def build_model(scene: Scene):
    """Compiles :func:`scene_spec` into a ``mujoco.MjModel``.

    Raises: ValueError if the hand MJCF does not parse or the scene with the hand does not compile (MuJoCo's
    message attached)."""
    spec = scene_spec(scene)
    try:
        return spec.compile()
    except Exception as e:
        if scene.hand_xml is None:
            raise
        raise ValueError(f"scene with hand does not compile: {e}") from e


def initial_data(model, scene: Scene):
    """``mujoco.MjData`` at the scene's pose (objects as placed, wrist mount at ``scene.arm_qpos``, its
    servos holding it there), after ``mj_forward``."""
    import mujoco

    data = mujoco.MjData(model)
    if scene.hand_xml is not None:
        for name, v in zip(ARM_JOINTS, scene.arm_qpos):
            data.qpos[model.jnt_qposadr[model.joint(name).id]] = v
            data.ctrl[model.actuator(f"{name}_servo").id] = v
    mujoco.mj_forward(model, data)
    return data


# ----------------------------------------------------------------------------------------------------------
# Rendering


@dataclasses.dataclass(frozen=True)
class RenderOutput:
    """One RGB-D frame.

    Attributes:
      rgb: [H, W, 3] uint8.
      depth: [H, W] float32 z-depth in metres (distance along the optical axis); 0 where nothing is within
        the camera's ``max_range`` (no reading).
      segmentation: [H, W] int32: object index i (``scene.objects[i]``) where its visual geoms are the
        nearest surface, :data:`SEG_HAND` on the hand or arm, :data:`SEG_BACKGROUND` elsewhere.
      intrinsics: camera intrinsics. T_world_cam: [4, 4] float64 pose (OpenCV axes) read from MuJoCo.
      sensor: the sensor model that produced ``rgb`` and ``depth`` ("ideal": as rendered;
        :func:`jaxhand.world.sensor.apply` sets it). registration_px: (dx, dy) the colour image's shift against
        the depth (pixels). The segmentation is always the rendered truth, registered to the depth.
    """

    rgb: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray
    intrinsics: cam.Intrinsics
    T_world_cam: np.ndarray
    sensor: str = "ideal"
    registration_px: tuple[float, float] = (0.0, 0.0)


def geom_labels(model, scene: Scene) -> np.ndarray:
    """[ngeom] int32: segmentation label of every geom (object index, SEG_HAND, or SEG_BACKGROUND)."""
    labels = np.full(model.ngeom, SEG_BACKGROUND, dtype=np.int32)
    body_label = {}
    for i, o in enumerate(scene.objects):
        body_label[model.body(o.name).id] = i
    hand_bodies = set()
    for b in range(model.nbody):
        name = model.body(b).name
        if name.startswith(HAND_PREFIX) or name == "arm_mount":
            hand_bodies.add(b)
    for g in range(model.ngeom):
        b = int(model.geom_bodyid[g])
        if b in body_label:
            labels[g] = body_label[b]
        elif b in hand_bodies:
            labels[g] = SEG_HAND
    return labels


class SceneRenderer:
    """Offscreen renderer of one scene's model (an OpenGL context; close it, or use ``with``).

    ``render(data=None)`` returns a :class:`RenderOutput` of the Kinect camera; pass a ``mujoco.MjData``
    to render a simulated state (e.g. after settling or during a grasp), else the scene's initial pose."""

    def __init__(self, scene: Scene, model=None):
        import mujoco

        self.scene = scene
        self.model = build_model(scene) if model is None else model
        self.data = initial_data(self.model, scene)
        c = scene.config.camera
        self._renderer = mujoco.Renderer(self.model, c.height, c.width)
        # The segmentation pass gets its own context without multisampling: MuJoCo draws each geom's ID as a
        # colour, and a multisampled buffer (NVIDIA's EGL honours offsamples, Mesa's llvmpipe did not for this
        # pass) resolves an edge pixel to a blend of two IDs, i.e. a third geom's label, which stretched boxes
        # by up to 207 px on an H100 (experiments/results/paper/segmentation_render_h100_vs_cpu.json). The
        # context reads offsamples once, when it is made.
        samples = int(self.model.vis.quality.offsamples)
        self.model.vis.quality.offsamples = 0
        try:
            self._seg_renderer = mujoco.Renderer(self.model, c.height, c.width)
        finally:
            self.model.vis.quality.offsamples = samples
        self._labels = geom_labels(self.model, scene)
        self._cam_id = self.model.camera(CAMERA_NAME).id
        self._geom_type = int(mujoco.mjtObj.mjOBJ_GEOM)

    def render(self, data=None) -> RenderOutput:
        data = self.data if data is None else data
        r = self._renderer
        c = self.scene.config.camera
        r.update_scene(data, CAMERA_NAME)
        rgb = r.render().copy()
        r.enable_depth_rendering()
        r.update_scene(data, CAMERA_NAME)
        depth = r.render().astype(np.float32)
        r.disable_depth_rendering()
        sr = self._seg_renderer
        sr.enable_segmentation_rendering()
        sr.update_scene(data, CAMERA_NAME)
        seg_raw = sr.render()
        sr.disable_segmentation_rendering()
        depth = np.where(np.isfinite(depth) & (depth > 0) & (depth <= c.max_range), depth, 0.0).astype(np.float32)
        ids, types = seg_raw[..., 0], seg_raw[..., 1]
        is_geom = (types == self._geom_type) & (ids >= 0)
        seg = np.full(ids.shape, SEG_BACKGROUND, dtype=np.int32)
        seg[is_geom] = self._labels[ids[is_geom]]
        T = cam.pose_from_mujoco(data.cam_xpos[self._cam_id], data.cam_xmat[self._cam_id])
        return RenderOutput(rgb=rgb, depth=depth, segmentation=seg, intrinsics=self.scene.intrinsics, T_world_cam=T)

    def close(self) -> None:
        for name in ("_renderer", "_seg_renderer"):
            r = getattr(self, name, None)
            if r is not None:
                r.close()
                setattr(self, name, None)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def render(scene: Scene, data=None) -> RenderOutput:
    """Renders one frame of ``scene`` (builds the model, renders, frees the GL context)."""
    with SceneRenderer(scene) as r:
        return r.render(data)


def _geom_surface_points(model, g: int, n: int = 48) -> np.ndarray:
    """[P, 3] points on the surface of geom ``g`` in its own frame (metres): a mesh's vertices, a box's
    corners, or a dense parametric sampling of a sphere / ellipsoid / cylinder / capsule (``n`` azimuths;
    the projected outline is then within ~1e-3 of a radius of the true one)."""
    import mujoco

    t, size = int(model.geom_type[g]), np.asarray(model.geom_size[g], dtype=np.float64)
    T = mujoco.mjtGeom
    if t == T.mjGEOM_MESH:
        m = int(model.geom_dataid[g])
        a, k = int(model.mesh_vertadr[m]), int(model.mesh_vertnum[m])
        return np.asarray(model.mesh_vert[a:a + k], dtype=np.float64)
    if t == T.mjGEOM_BOX:
        return np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * size
    az = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    el = np.linspace(-np.pi / 2, np.pi / 2, n // 2 + 1)
    A, E = np.meshgrid(az, el)
    unit = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    if t == T.mjGEOM_SPHERE:
        return unit * size[0]
    if t == T.mjGEOM_ELLIPSOID:
        return unit * size
    ring = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], -1) * size[0]
    if t == T.mjGEOM_CYLINDER:
        return np.concatenate([ring + [0, 0, -size[1]], ring + [0, 0, size[1]]])
    if t == T.mjGEOM_CAPSULE:
        cap = unit * size[0]
        return np.concatenate([cap + [0, 0, -size[1]], cap + [0, 0, size[1]]])
    raise ValueError(f"geom {g}: type {t} has no surface sampling")


def projected_boxes(model, data, scene: "Scene", intrinsics: cam.Intrinsics, T_world_cam) -> np.ndarray:
    """Boxes of each object's whole rendered geometry projected into the camera, ignoring occlusion.

    An independent reference for the segmentation render: an object's visible pixels (its box from
    :func:`visible_boxes`) always lie inside this box, and an object that nothing hides and the image does
    not cut off fills it to within a pixel. Only the rendered geoms count (MuJoCo's default visible groups,
    ``rgba`` alpha > 0), posed by ``data`` (after ``mj_forward``).

    Args:
      model, data: the scene's compiled ``mujoco.MjModel`` and ``mujoco.MjData``.
      scene: the scene (object ``i`` is ``scene.objects[i]``).
      intrinsics, T_world_cam: the camera ([4, 4] OpenCV axes, camera to world).

    Returns:
      [N, 4] float64 xyxy pixels (continuous coordinates, not clipped to the image); NaN rows for objects
      with a point at or behind the camera plane.
    """
    import mujoco

    labels = geom_labels(model, scene)
    visible_group = np.asarray(mujoco.MjvOption().geomgroup, dtype=bool)
    T_cam_world = cam.invert_pose(np.asarray(T_world_cam, dtype=np.float64))
    out = np.full((len(scene.objects), 4), np.nan)
    for i in range(len(scene.objects)):
        pts = []
        for g in np.nonzero(labels == i)[0]:
            if not visible_group[min(int(model.geom_group[g]), len(visible_group) - 1)] or model.geom_rgba[g][3] <= 0:
                continue
            local = _geom_surface_points(model, int(g))
            pts.append(local @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g])
        if not pts:
            continue
        uv, z = cam.project(cam.transform_points(T_cam_world, np.concatenate(pts)), intrinsics)
        if np.all(z > 1e-6):
            out[i] = (uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max())
    return out


def visible_boxes(segmentation, num_objects: int, min_area: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Boxes of the visible pixels of each object.

    Args:
      segmentation: [H, W] int labels (object index >= 0). num_objects: N.
      min_area: objects with fewer visible pixels get no box.

    Returns:
      boxes [N, 4] float32 xyxy (pixel edges: x0 = first column, x1 = last column + 1; 0 where absent),
      areas [N] int64 visible pixel counts (0 where absent or below min_area).

    Raises: ValueError if segmentation is not 2-D integer.
    """
    seg = np.asarray(segmentation)
    if seg.ndim != 2 or not np.issubdtype(seg.dtype, np.integer):
        raise ValueError(f"segmentation must be a 2-D integer array, got {seg.shape} {seg.dtype}")
    boxes = np.zeros((num_objects, 4), dtype=np.float32)
    areas = np.zeros(num_objects, dtype=np.int64)
    for i in range(num_objects):
        rows, cols = np.nonzero(seg == i)
        if len(rows) < max(min_area, 1):
            continue
        boxes[i] = (cols.min(), rows.min(), cols.max() + 1, rows.max() + 1)
        areas[i] = len(rows)
    return boxes, areas
