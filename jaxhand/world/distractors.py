"""Distractors: shapes on the table that are none of the object classes, for a detector to learn to ignore.

A distractor is a fixed body (welded to the world: an obstacle to a hand and to the objects) standing on the
table top, rendered in geom group 2. Boxes and pads collide as they look; cylinders and ellipsoids collide as
convex hulls in the hidden group 3 (a 16-gon prism around the cylinder, 52 points on the ellipsoid), the
geometry MJX collides with a hand's capsules and boxes and with the objects' meshes. It is no object: the
segmentation labels it background (:data:`jaxhand.world.scene.SEG_BACKGROUND`), it gets no box and no annotation,
and an object behind it loses the pixels it hides, as behind any occluder.

Shapes (:data:`jaxhand.world.randomization.DISTRACTOR_SHAPES`), with ``s`` drawn from
``Randomization.distractor_half_size`` (metres) and every factor uniform in its range; the proportions keep each
shape apart from the classes (:data:`jaxhand.world.objects.CLASSES`):

- ``box``: half sides ``s_x``, ``s_y`` drawn independently, half height (0.25 to 0.6) x the smaller: a slab or a
  bar lying flat, never a cube.
- ``cylinder``: radius ``s``, half height (0.1 to 0.3) x the radius: a puck or lid, lower than a bowl, far from a
  can, a cup or a bottle.
- ``ellipsoid``: radii ``s``, (0.45 to 0.75) x ``s``, and (0.6 to 1) x the second, lying on the table: an egg or a
  pebble, never a ball.
- ``pad``: half sides 1.5 ``s_x``, 1.5 ``s_y``, 1.5 to 4 mm half thick: a coaster, a notepad, a mat.

Colours are uniform in the RGB cube, textured with ``Randomization.object_texture_p`` (the objects' probabilities,
so texture is no cue either). Centres are uniform within ``SceneConfig.workspace_half`` + 10 cm (x and y), kept
so that the footprint stays on the table, and :data:`CLEARANCE` from every object's and every other
distractor's footprint circle; a distractor that finds no place in ``SceneConfig.max_tries`` tries is dropped.
"""
from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from jaxhand.world.objects import TEXTURES, add_material
from jaxhand.world.randomization import DISTRACTOR_SHAPES, Randomization, draw_choice
from jaxhand.world.spec_util import rounded

CLEARANCE = 0.01
"""Least gap (metres) between a distractor's footprint circle and an object's or another distractor's."""

SPREAD = 0.10
"""How far (metres) beyond ``SceneConfig.workspace_half`` distractor centres may go."""

_GEOM_TYPE = {"box": "box", "pad": "box", "cylinder": "cylinder", "ellipsoid": "ellipsoid"}
_HULL_SIDES = 16


@dataclasses.dataclass(frozen=True)
class Distractor:
    """A distractor in a scene.

    Attributes:
      name: MJCF body name (its geom is ``{name}_geom``, its material ``{name}_mat``).
      shape: one of :data:`jaxhand.world.randomization.DISTRACTOR_SHAPES`.
      half_extents: (x, y, z) half sizes in its body frame (metres): a box's or pad's half sides; a cylinder's
        radius twice, then its half height; an ellipsoid's three radii.
      pos: world position (metres) of its centre, ``half_extents[2]`` above the table top. yaw: radians about z.
      rgba, rgba2, texture: colour, second texture colour and texture (:data:`jaxhand.world.objects.TEXTURES`).
    """

    name: str
    shape: str
    half_extents: tuple[float, float, float]
    pos: tuple[float, float, float]
    yaw: float
    rgba: tuple[float, float, float, float]
    rgba2: tuple[float, float, float, float]
    texture: str = "none"

    def __post_init__(self):
        if self.shape not in DISTRACTOR_SHAPES:
            raise ValueError(f"unknown distractor shape {self.shape!r}; expected one of {DISTRACTOR_SHAPES}")
        e = tuple(float(v) for v in self.half_extents)
        if len(e) != 3 or not all(math.isfinite(v) and v > 0 for v in e):
            raise ValueError(f"half_extents must be 3 finite numbers > 0, got {self.half_extents!r}")
        if self.texture not in TEXTURES:
            raise ValueError(f"unknown texture {self.texture!r}; expected one of {TEXTURES}")
        object.__setattr__(self, "half_extents", e)

    @property
    def quat(self) -> tuple[float, float, float, float]:
        """MuJoCo (w, x, y, z) quaternion of the yaw."""
        return (math.cos(self.yaw / 2), 0.0, 0.0, math.sin(self.yaw / 2))

    @property
    def radius(self) -> float:
        """Radius (metres) of the circle about the centre that holds the footprint, whatever the yaw."""
        hx, hy, _ = self.half_extents
        return float(math.hypot(hx, hy)) if _GEOM_TYPE[self.shape] == "box" else float(max(hx, hy))

    def to_dict(self) -> dict:
        """JSON-ready record: name, shape, half_extents, position, yaw."""
        return {"name": self.name, "shape": self.shape, "half_extents": list(self.half_extents),
                "position": list(self.pos), "yaw": self.yaw}


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _half_extents(rng: np.random.Generator, shape: str, lo: float, hi: float) -> tuple[float, float, float]:
    if shape == "box":
        hx, hy = _u(rng, lo, hi), _u(rng, lo, hi)
        return hx, hy, min(hx, hy) * _u(rng, 0.25, 0.6)
    if shape == "pad":
        return 1.5 * _u(rng, lo, hi), 1.5 * _u(rng, lo, hi), _u(rng, 0.0015, 0.004)
    if shape == "cylinder":
        r = _u(rng, lo, hi)
        return r, r, r * _u(rng, 0.1, 0.3)
    a = _u(rng, lo, hi)
    b = a * _u(rng, 0.45, 0.75)
    return a, b, b * _u(rng, 0.6, 1.0)


def sample_distractors(rng: np.random.Generator, r: Randomization, table_z: float, table_half_size,
                       workspace_half, keep_out, max_tries: int) -> tuple[Distractor, ...]:
    """Draws and places ``r.num_distractors`` distractors on the table (module docstring); no random number is
    drawn when ``r.num_distractors`` is (0, 0).

    Args:
      rng: NumPy generator. r: the ranges. table_z: table top height (metres).
      table_half_size, workspace_half: (x, y) half sizes (metres) of the table top and of the object region.
      keep_out: ``(xy [2], radius)`` footprint circles (metres) of the objects to stay clear of.
      max_tries: placement attempts per distractor.

    Returns: the placed distractors, named ``distractor0``, ``distractor1``, ... in order.
    """
    lo, hi = r.num_distractors
    if hi == 0:
        return ()
    n = int(rng.integers(lo, hi + 1))
    circles = [(np.asarray(xy, dtype=np.float64)[:2], float(rad)) for xy, rad in keep_out]
    region = np.minimum(np.asarray(workspace_half, dtype=np.float64) + SPREAD, np.asarray(table_half_size))
    out: list[Distractor] = []
    for _ in range(n):
        shape = r.distractor_shapes[int(rng.integers(len(r.distractor_shapes)))]
        e = _half_extents(rng, shape, *r.distractor_half_size)
        rgb = rng.uniform(0.0, 1.0, 3)
        rgb2 = np.clip(rgb * _u(rng, 0.3, 0.7) + rng.normal(0.0, 0.05, 3), 0.0, 1.0)
        texture = TEXTURES[draw_choice(rng, r.object_texture_p)]
        probe = Distractor("probe", shape, e, (0.0, 0.0, 0.0), 0.0, (*rgb.tolist(), 1.0), (*rgb2.tolist(), 1.0),
                           texture)
        half = np.maximum(region - probe.radius, 0.0)
        for _ in range(max_tries):
            xy = np.array([_u(rng, -half[0], half[0]), _u(rng, -half[1], half[1])])
            yaw = _u(rng, -math.pi, math.pi)
            if any(np.hypot(*(xy - c)) < probe.radius + rc + CLEARANCE for c, rc in circles):
                continue
            d = dataclasses.replace(probe, name=f"distractor{len(out)}", pos=(float(xy[0]), float(xy[1]),
                                    float(table_z + e[2])), yaw=yaw)
            out.append(d)
            circles.append((xy, d.radius))
            break
    return tuple(out)


def hull_vertices(d: Distractor) -> np.ndarray | None:
    """[V, 3] vertices (metres, body frame) of the convex collision hull of a cylinder (a prism of 16 sides
    circumscribing it) or an ellipsoid (points on its surface: 5 latitudes of 10 and the poles); None for the
    shapes that collide as their own box."""
    hx, hy, hz = d.half_extents
    if d.shape == "cylinder":
        t = (np.arange(_HULL_SIDES) + 0.5) * (2 * np.pi / _HULL_SIDES)
        r = hx / math.cos(math.pi / _HULL_SIDES)
        ring = np.stack([r * np.cos(t), r * np.sin(t)], -1)
        return np.concatenate([np.c_[ring, np.full(_HULL_SIDES, -hz)], np.c_[ring, np.full(_HULL_SIDES, hz)]])
    if d.shape == "ellipsoid":
        lat = np.linspace(-np.pi / 2, np.pi / 2, 7)[1:-1]
        lon = np.arange(10) * (2 * np.pi / 10)
        la, lo = np.meshgrid(lat, lon)
        unit = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], -1).reshape(-1, 3)
        unit = np.concatenate([unit, [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]])
        return unit * np.array([hx, hy, hz])
    return None


def add_distractor(mjspec, d: Distractor):
    """Adds the distractor to ``mjspec``: its material (and texture), its collision hull (cylinder, ellipsoid)
    and a fixed body (no joint) under the world body at ``d.pos`` / ``d.quat``, holding the geom ``{name}_geom``
    in group 2, colliding itself (box, pad) or beside the collision hull ``{name}_col`` in group 3. Contacts:
    condim 3, friction (0.8, 0.01, 0.0001). Numbers are rounded to 9 significant digits. Returns the body."""
    G = mujoco.mjtGeom
    hull = hull_vertices(d)
    if hull is not None:
        mjspec.add_mesh(name=f"{d.name}_hull", uservert=rounded(hull, 9))
    add_material(mjspec, d.name, d.rgba, d.rgba2, d.texture)
    hx, hy, hz = d.half_extents
    kind = _GEOM_TYPE[d.shape]
    size = rounded((hx, hz, 0.0) if kind == "cylinder" else (hx, hy, hz), 9)
    contact = dict(condim=3, friction=[0.8, 0.01, 0.0001])
    body = mjspec.worldbody.add_body(name=d.name, pos=rounded(d.pos, 9), quat=rounded(d.quat, 9))
    geom_type = {"box": G.mjGEOM_BOX, "cylinder": G.mjGEOM_CYLINDER, "ellipsoid": G.mjGEOM_ELLIPSOID}[kind]
    look = body.add_geom(name=f"{d.name}_geom", type=geom_type, size=size, material=f"{d.name}_mat", group=2)
    if hull is None:
        look.condim, look.friction = contact["condim"], contact["friction"]
    else:
        look.contype, look.conaffinity = 0, 0
        body.add_geom(name=f"{d.name}_col", type=G.mjGEOM_MESH, meshname=f"{d.name}_hull", group=3,
                      rgba=rounded(d.rgba, 9), **contact)
    return body
