"""Tabletop objects the paper detects and grasps (cube, cup, bowl, bottle) plus two small ones (ball, can).

Each object is an :class:`ObjectSpec` (kind, size parameters in metres, colours, mass, friction) that goes into a
``mujoco.MjSpec`` through :func:`add_object`: :func:`add_object_assets` (meshes, texture, material) and
:func:`add_object_body` (a body with a free joint).

Body frame: origin at the centre of the object's collision bounding box, +z up when upright, so an upright
object resting on a surface at height ``s`` has its body at ``z = s + object_half_height(spec)``.
A cup's handle points along the body's +x axis.

Collision geometry is what MJX (mujoco 3.17) can collide with everything a hand is made of (capsules, boxes,
spheres) and with the floor plane: boxes, spheres, capsules and convex meshes (given as vertices only,
MuJoCo takes their hull). No cylinders (MJX has no cylinder-box or cylinder-mesh pair) and no geom margins
(MJX has no margin for meshes). Every hull face has at most ``BOTTLE_SIDES`` = 20 vertices (MJX's hull faces are
capped at 20). Collision geoms are in geom group 3 (hidden in default renders); visual geoms are in group 2 with
``contype = conaffinity = 0`` and zero mass, and may be hollow (cups, bowls) or non-convex.
Cups and bowls collide as hollow vessels (a base disc and a wall tiled by convex prisms, :data:`VESSEL_WALL`
thick), so a thumb fits inside the rim; the other kinds as solids. The body's mass is carried by its collision
geoms alone, split by their volumes, so its inertia is that of the collision shape at uniform density.

Geom names are ``{name}_col{i}`` (collision) and ``{name}_vis{i}`` (visual); the joint is ``{name}_free``;
a site ``{name}_center`` marks the body origin. Asset names are prefixed with ``{name}_``.
"""
from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from jaxhand.world.spec_util import rounded, rounded1

CLASSES: tuple[str, ...] = ("cube", "cup", "bowl", "bottle", "ball", "can")
"""Object kinds, in category order (COCO category id = index + 1)."""

N_SIDES = 12
"""Polygon sides of revolved collision hulls (cup, bowl, can; a bottle's body has :data:`BOTTLE_SIDES`)."""

BOTTLE_SIDES = 20
"""Polygon sides of a bottle body's collision hull (MJX caps hull faces at 20 vertices). Why more than
:data:`N_SIDES`: a side grasp closes on the body, and on a 12-gon its verdict turned on the polygon's yaw, which
no view can see on a round bottle (the true bottle at its exact position held or slipped as the hull turned by
a fraction of a side)."""


def hull_sides(kind: str) -> int:
    """Polygon sides of the collision hull of a revolved object of ``kind`` (its yaw is unseen within one side)."""
    return BOTTLE_SIDES if kind == "bottle" else N_SIDES

_VIS_SIDES = 32  # visual meshes are only rendered, so they can be smooth

# Meaning of ObjectSpec.size per kind (all metres); the sampler ranges are realistic tabletop sizes that a
# ~19 cm adult hand can grasp.
SIZE_FIELDS: dict[str, tuple[str, ...]] = {
    "cube": ("edge",),
    "cup": ("radius_bottom", "radius_top", "height"),
    "bowl": ("radius_bottom", "radius_top", "height"),
    "bottle": ("radius", "height", "neck_radius", "neck_length", "shoulder_length"),
    "ball": ("radius",),
    "can": ("radius", "height"),
}

TEXTURES: tuple[str, ...] = ("none", "checker", "gradient", "noise")

TEXTURE_P: tuple[float, ...] = (0.55, 0.15, 0.15, 0.15)
"""Probabilities of :data:`TEXTURES`, in that order, with which :func:`sample_object` textures an object (most are
plain coloured, like the paper's; some carry a pattern so that a detector sees texture)."""

COLOUR_JITTER = 0.06
"""Standard deviation of the Gaussian noise :func:`sample_object` adds to each RGB channel (in [0, 1]) of an
object's palette colour."""

_SIZE_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "cube": {"edge": (0.04, 0.07)},
    "cup": {"radius_top": (0.035, 0.045), "height": (0.07, 0.10), "bottom_ratio": (0.70, 0.90)},
    "bowl": {"radius_top": (0.060, 0.075), "height": (0.05, 0.07), "bottom_ratio": (0.40, 0.55)},
    "bottle": {"radius": (0.030, 0.035), "height": (0.18, 0.22), "neck_radius": (0.012, 0.016),
               "neck_length": (0.03, 0.05), "shoulder_length": (0.03, 0.05)},
    "ball": {"radius": (0.030, 0.045)},
    "can": {"radius": (0.026, 0.034), "height": (0.09, 0.125)},
}
_MASS_RANGES: dict[str, tuple[float, float]] = {
    "cube": (0.04, 0.25), "cup": (0.10, 0.35), "bowl": (0.15, 0.40),
    "bottle": (0.20, 0.80), "ball": (0.05, 0.20), "can": (0.15, 0.40),
}
# Base colours per kind (a palette of plausible ones); the sampler jitters them.
_PALETTES: dict[str, tuple[tuple[float, float, float], ...]] = {
    "cube": ((0.85, 0.15, 0.12), (0.15, 0.35, 0.85), (0.95, 0.80, 0.10), (0.20, 0.70, 0.25), (0.70, 0.50, 0.30)),
    "cup": ((0.95, 0.95, 0.92), (0.20, 0.30, 0.60), (0.80, 0.20, 0.20), (0.30, 0.30, 0.30), (0.95, 0.60, 0.15)),
    "bowl": ((0.96, 0.94, 0.90), (0.60, 0.40, 0.25), (0.25, 0.55, 0.65), (0.85, 0.75, 0.55), (0.55, 0.15, 0.20)),
    "bottle": ((0.30, 0.60, 0.35), (0.45, 0.70, 0.90), (0.85, 0.85, 0.85), (0.40, 0.22, 0.10), (0.15, 0.20, 0.50)),
    "ball": ((0.90, 0.45, 0.10), (0.95, 0.90, 0.20), (0.20, 0.50, 0.90), (0.90, 0.20, 0.50), (0.95, 0.95, 0.95)),
    "can": ((0.80, 0.10, 0.10), (0.75, 0.75, 0.78), (0.10, 0.40, 0.20), (0.10, 0.20, 0.60), (0.95, 0.75, 0.10)),
}


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """One object instance.

    Attributes:
      kind: one of :data:`CLASSES`.
      size: per-kind parameters in metres, named by ``SIZE_FIELDS[kind]``:
        cube (edge,) full edge length; cup and bowl (radius_bottom, radius_top, height) outer radii of the
        base and rim and the outer height (a cup has a handle outside that envelope, visual only); bottle
        (radius, height, neck_radius, neck_length, shoulder_length) body radius, total height, neck radius
        and length, and the height of the tapered shoulder between body and neck; ball (radius,);
        can (radius, height).
      rgba: base colour, 4 floats in [0, 1].
      mass: kilograms, > 0.
      friction: MuJoCo (sliding, torsional, rolling) coefficients, >= 0.
      texture: one of :data:`TEXTURES` (visual only).
      rgba2: second texture colour (checker / gradient), 4 floats in [0, 1].

    Raises:
      ValueError: unknown kind or texture, wrong number of size parameters, non-finite or non-positive
        sizes, inconsistent sizes (e.g. a cup wider at the base than at the rim is allowed, a bottle neck
        wider than its body is not), colours outside [0, 1], mass <= 0, negative friction.
    """

    kind: str
    size: tuple[float, ...]
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)
    mass: float = 0.1
    friction: tuple[float, float, float] = (0.8, 0.01, 0.0001)
    texture: str = "none"
    rgba2: tuple[float, float, float, float] = (0.2, 0.2, 0.2, 1.0)

    def __post_init__(self):
        if self.kind not in CLASSES:
            raise ValueError(f"unknown object kind {self.kind!r}; expected one of {CLASSES}")
        size = tuple(float(s) for s in self.size)
        fields = SIZE_FIELDS[self.kind]
        if len(size) != len(fields):
            raise ValueError(f"{self.kind} size needs {len(fields)} values {fields}, got {len(size)}")
        if not all(math.isfinite(s) and s > 0 for s in size):
            raise ValueError(f"{self.kind} sizes must be finite and > 0, got {size}")
        if self.kind == "bottle":
            radius, height, neck_r, neck_len, shoulder = size
            if neck_r >= radius:
                raise ValueError(f"bottle neck_radius {neck_r} must be < radius {radius}")
            if neck_len + shoulder >= height:
                raise ValueError(f"bottle neck_length + shoulder_length must be < height {height}")
        object.__setattr__(self, "size", size)
        for name in ("rgba", "rgba2"):
            c = tuple(float(v) for v in getattr(self, name))
            if len(c) != 4 or not all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in c):
                raise ValueError(f"{name} must be 4 floats in [0, 1], got {getattr(self, name)}")
            object.__setattr__(self, name, c)
        mass = float(self.mass)
        if not (math.isfinite(mass) and mass > 0):
            raise ValueError(f"mass must be finite and > 0 kg, got {self.mass}")
        object.__setattr__(self, "mass", mass)
        fr = tuple(float(v) for v in self.friction)
        if len(fr) != 3 or not all(math.isfinite(v) and v >= 0 for v in fr):
            raise ValueError(f"friction must be 3 finite floats >= 0, got {self.friction}")
        object.__setattr__(self, "friction", fr)
        if self.texture not in TEXTURES:
            raise ValueError(f"unknown texture {self.texture!r}; expected one of {TEXTURES}")

    @property
    def params(self) -> dict[str, float]:
        """Size parameters by name (metres)."""
        return dict(zip(SIZE_FIELDS[self.kind], self.size))


FRICTION_RANGES: dict[str, tuple[float, float]] = {"sliding": (0.5, 1.2), "torsional": (0.005, 0.02)}
"""Ranges :func:`sample_object` draws the sliding and torsional friction coefficients from (every class)."""


def class_distribution(kind: str) -> dict:
    """The ranges :func:`sample_object` draws an object of ``kind`` from (copies; metres, kilograms):
    ``size`` (dict of (lo, hi) per sampled parameter; cup and bowl sample ``radius_top``, ``height`` and
    ``bottom_ratio`` = radius_bottom / radius_top), ``mass`` (lo, hi) and ``friction`` (dict as
    :data:`FRICTION_RANGES`). What a robot may assume about an instance of a known class.

    Raises: ValueError for an unknown kind."""
    if kind not in CLASSES:
        raise ValueError(f"unknown object kind {kind!r}; expected one of {CLASSES}")
    return {"size": dict(_SIZE_RANGES[kind]), "mass": _MASS_RANGES[kind], "friction": dict(FRICTION_RANGES)}


def _u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(lo_hi[0], lo_hi[1]))


def sample_object(kind: str, rng: np.random.Generator, *, colour_jitter: float = COLOUR_JITTER,
                  p_random_colour: float = 0.0, texture_p: tuple[float, ...] = TEXTURE_P) -> ObjectSpec:
    """Draws one object of ``kind`` with randomized size, colour, texture, mass and friction.

    Args:
      kind: one of :data:`CLASSES`.
      rng: NumPy generator; the draw is a deterministic function of its state.
      colour_jitter: standard deviation of the Gaussian noise added to each RGB channel (in [0, 1]) of the base
        colour, which is one of the class's palette colours.
      p_random_colour: probability that the base colour is uniform in the RGB cube instead of a palette colour
        (0: never, and no random number is drawn for it).
      texture_p: probabilities of :data:`TEXTURES`, in that order.

    Returns:
      ObjectSpec. Sizes (metres): cube edge 4-7 cm; cup 7-10 cm tall, rim radius 3.5-4.5 cm; bowl 12-15 cm
      across, 5-7 cm tall; bottle 6-7 cm across, 18-22 cm tall; ball radius 3-4.5 cm; can radius 2.6-3.4 cm,
      9-12.5 cm tall. Sliding friction 0.5-1.2.

    Raises:
      ValueError: unknown kind, a negative or non-finite colour_jitter, p_random_colour outside [0, 1],
        texture_p not one probability per texture summing to 1. TypeError: rng is not a numpy Generator.
    """
    if kind not in CLASSES:
        raise ValueError(f"unknown object kind {kind!r}; expected one of {CLASSES}")
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if not (math.isfinite(colour_jitter) and colour_jitter >= 0):
        raise ValueError(f"colour_jitter must be finite and >= 0, got {colour_jitter}")
    if not 0.0 <= p_random_colour <= 1.0:
        raise ValueError(f"p_random_colour must be in [0, 1], got {p_random_colour}")
    tp = np.asarray(texture_p, dtype=np.float64)
    if tp.shape != (len(TEXTURES),) or np.any(tp < 0) or not math.isclose(float(tp.sum()), 1.0, abs_tol=1e-9):
        raise ValueError(f"texture_p must be {len(TEXTURES)} probabilities {TEXTURES} summing to 1, got {texture_p}")
    r = _SIZE_RANGES[kind]
    if kind == "cube":
        size = (_u(rng, r["edge"]),)
    elif kind in ("cup", "bowl"):
        top = _u(rng, r["radius_top"])
        size = (top * _u(rng, r["bottom_ratio"]), top, _u(rng, r["height"]))
    elif kind == "bottle":
        size = (_u(rng, r["radius"]), _u(rng, r["height"]), _u(rng, r["neck_radius"]),
                _u(rng, r["neck_length"]), _u(rng, r["shoulder_length"]))
    elif kind == "ball":
        size = (_u(rng, r["radius"]),)
    else:  # can
        size = (_u(rng, r["radius"]), _u(rng, r["height"]))
    palette = _PALETTES[kind]
    base = np.asarray(palette[int(rng.integers(len(palette)))])
    if p_random_colour > 0 and rng.random() < p_random_colour:
        base = rng.uniform(0.0, 1.0, 3)
    rgb = np.clip(base + rng.normal(0.0, colour_jitter, 3), 0.0, 1.0)
    rgb2 = np.clip(rgb * _u(rng, (0.3, 0.7)) + rng.normal(0.0, 0.05, 3), 0.0, 1.0)
    texture = TEXTURES[int(rng.choice(len(TEXTURES), p=tp))]
    return ObjectSpec(
        kind=kind,
        size=size,
        rgba=(*rgb.tolist(), 1.0),
        mass=_u(rng, _MASS_RANGES[kind]),
        friction=(_u(rng, FRICTION_RANGES["sliding"]), _u(rng, FRICTION_RANGES["torsional"]), 1e-4),
        texture=texture,
        rgba2=(*rgb2.tolist(), 1.0),
    )


def object_half_extents(spec: ObjectSpec, visual: bool = False) -> np.ndarray:
    """Half extents [3] float64 (metres) of the object's axis-aligned bounding box in its body frame.

    The box is centred at the body origin for the collision geometry; with ``visual=True`` it covers the
    visual geometry too (a cup's handle widens +x; the box is then no longer centred in x, and the value
    returned is the largest distance from the origin per axis).
    """
    p = spec.params
    if spec.kind == "cube":
        e = np.full(3, p["edge"] / 2)
    elif spec.kind in ("cup", "bowl"):
        rmax = max(p["radius_top"], p["radius_bottom"])
        e = np.array([rmax, rmax, p["height"] / 2])
        if visual and spec.kind == "cup":
            e[0] = p["radius_top"] + _cup_handle_reach(spec)
    elif spec.kind == "bottle":
        e = np.array([p["radius"], p["radius"], p["height"] / 2])
    elif spec.kind == "ball":
        e = np.full(3, p["radius"])
    else:
        e = np.array([p["radius"], p["radius"], p["height"] / 2])
    return e.astype(np.float64)


def object_half_height(spec: ObjectSpec) -> float:
    """Half the upright collision height (metres): the body origin's height above a supporting surface."""
    return float(object_half_extents(spec)[2])


def object_bottom_z(spec: ObjectSpec) -> float:
    """z (metres) of the lowest collision point in the body frame when upright (= -half height)."""
    return -object_half_height(spec)


def object_rest_z(spec: ObjectSpec, surface_z: float = 0.0) -> float:
    """Body-origin z (metres) at which the upright object rests on a horizontal surface at ``surface_z``."""
    return float(surface_z) + object_half_height(spec)


def inflated(spec: ObjectSpec, margin: float) -> ObjectSpec:
    """The object grown outward by ``margin`` metres (>= 0) on every side it has: every radius + margin, a
    cube's edge + 2 margin. Heights of cups, bowls, bottles and cans are kept (their tops are not what a
    neighbouring grasp grazes, and they stay standing on the same surface); a cube and a ball grow upward
    too, so their body origin rises by ``object_half_height(new) - object_half_height(spec)`` to stay on the
    surface. A padded collision model for obstacles whose size and position perception only estimates.
    Raises ValueError on a negative or non-finite margin."""
    m = float(margin)
    if not (math.isfinite(m) and m >= 0):
        raise ValueError(f"margin must be finite and >= 0, got {margin}")
    grow = {"edge": 2 * m, "radius": m, "radius_top": m, "radius_bottom": m, "neck_radius": m}
    size = tuple(v + grow.get(f, 0.0) for f, v in zip(SIZE_FIELDS[spec.kind], spec.size))
    return dataclasses.replace(spec, size=size)


# ----------------------------------------------------------------------------------------------------------
# Geometry helpers


def _ring(radius: float, z: float, n: int) -> np.ndarray:
    # Vertices on a regular n-gon circumscribing the circle of ``radius``: the hull then contains the
    # nominal round shape, and the flat sides face +-x and +-y (a grasp across the object hits faces).
    t = (np.arange(n) + 0.5) * (2 * np.pi / n)
    rc = radius / np.cos(np.pi / n)
    return np.stack([rc * np.cos(t), rc * np.sin(t), np.full(n, z)], axis=1)


def _hull_vertices(profile: list[tuple[float, float]], n: int = N_SIDES) -> np.ndarray:
    """Vertices [len(profile)*n, 3] of a revolved convex hull; profile is (radius, z) pairs."""
    return np.concatenate([_ring(r, z, n) for r, z in profile], axis=0)


def _revolve_surface(profile: list[tuple[float, float]], n: int = _VIS_SIDES):
    """Closed triangle surface of revolution of a profile polyline whose ends lie on the axis (r = 0).

    Returns (vertices [V,3], faces [F,3] int, texcoords [V,2]) with outward (counter-clockwise) winding.
    The seam is duplicated so texture u runs 0..1 around the axis and v along the profile's arc length.
    """
    prof = np.asarray(profile, dtype=np.float64)
    seg = np.linalg.norm(np.diff(prof, axis=0), axis=1)
    v_coord = np.concatenate([[0.0], np.cumsum(seg)]) / max(seg.sum(), 1e-12)
    t = np.linspace(0.0, 2 * np.pi, n + 1)
    verts, uvs = [], []
    for (r, z), v in zip(prof, v_coord):
        verts.append(np.stack([r * np.cos(t), r * np.sin(t), np.full(n + 1, z)], axis=1))
        uvs.append(np.stack([t / (2 * np.pi), np.full(n + 1, v)], axis=1))
    verts = np.concatenate(verts)
    uvs = np.concatenate(uvs)
    faces = []
    m = n + 1
    for i in range(len(prof) - 1):
        for j in range(n):
            a, b = i * m + j, i * m + j + 1
            c, d = (i + 1) * m + j + 1, (i + 1) * m + j
            if prof[i, 0] > 1e-12:
                faces.append((a, b, c))
            if prof[i + 1, 0] > 1e-12:
                faces.append((a, c, d))
    faces = np.asarray(faces, dtype=np.int64)
    # Signed volume decides the winding: flip so normals point out.
    tri = verts[faces]
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    if vol < 0:
        faces = faces[:, ::-1]
    return verts, faces, uvs


def _wall(kind_params: dict[str, float], thickness: float):
    """Profile (r, z) of a thin-walled open vessel (cup, bowl) from outer base centre to inner base centre."""
    rb, rt, h = kind_params["radius_bottom"], kind_params["radius_top"], kind_params["height"]
    z0, z1 = -h / 2, h / 2
    return [(0.0, z0), (rb, z0), (rt, z1), (rt - thickness, z1), (rb - thickness, z0 + thickness),
            (0.0, z0 + thickness)]


def _bowl_outer(p: dict[str, float], k: int = 5) -> list[tuple[float, float]]:
    # A rounded bowl: radius grows like sin (concave in z), so the revolved solid stays convex.
    rb, rt, h = p["radius_bottom"], p["radius_top"], p["height"]
    s = np.linspace(0.0, 1.0, k)
    return [(rb + (rt - rb) * math.sin(0.5 * math.pi * si), -h / 2 + h * si) for si in s]


VESSEL_WALL = 0.005
"""Wall thickness (metres, horizontal) of the cup's and bowl's hollow collision model: at least the visual
shell's 2.4-4 mm, so that a fingertip pressed a few millimetres into the wall from either side cannot be pushed
through it (the contact normal of a thin convex part flips once a capsule's centre passes its mid-plane)."""

BOWL_BANDS = 3
"""Height bands of the bowl's collision wall (the rounded profile as a polyline of BOWL_BANDS segments); a
cup's straight, tapered wall is one band."""


def vessel_collision_profile(kind: str, p: dict[str, float]) -> np.ndarray:
    """Outer profile ``[bands + 1, 2]`` (radius, z) of a cup's or bowl's collision wall (metres, body frame),
    base to rim: the bowl's rounded curve (:func:`_bowl_outer`, BOWL_BANDS segments) or the cup's straight
    taper; the wall's inner surface lies :data:`VESSEL_WALL` further in (horizontally), the base disc is
    :data:`VESSEL_WALL` thick."""
    if kind == "bowl":
        return np.asarray(_bowl_outer(p, BOWL_BANDS + 1), np.float64)
    if kind == "cup":
        h = p["height"]
        return np.asarray([(p["radius_bottom"], -h / 2), (p["radius_top"], h / 2)], np.float64)
    raise ValueError(f"vessel_collision_profile: {kind!r} is not a hollow vessel (cup, bowl)")


def bottle_collision_profile(p: dict[str, float]) -> np.ndarray:
    """Profile ``[5, 2]`` (radius, z) of a bottle's convex collision hull (metres, body frame), base to the
    neck: the body, then the shoulder narrowing to the neck radius along a quarter cosine (three vertices); the
    neck above it is a capsule of ``neck_radius``."""
    r, h, rn, ln, ls = p["radius"], p["height"], p["neck_radius"], p["neck_length"], p["shoulder_length"]
    zs = h / 2 - ln - ls
    shoulder = [(rn + (r - rn) * math.cos(0.5 * math.pi * s), zs + ls * s) for s in (0.0, 0.5, 1.0)]
    return np.asarray([(r, -h / 2)] + shoulder, np.float64)


def bowl_collision_profile(p: dict[str, float]) -> np.ndarray:
    """:func:`vessel_collision_profile` of a bowl."""
    return vessel_collision_profile("bowl", p)


def _vessel_num_parts(kind: str) -> int:
    return 1 + N_SIDES * (BOWL_BANDS if kind == "bowl" else 1)


def _vessel_collision_parts(kind: str, p: dict[str, float]) -> list[np.ndarray]:
    """Vertices of a cup's or bowl's convex collision parts (body frame, metres): a base disc (an
    N_SIDES-gon prism, VESSEL_WALL thick) and, per height band and polygon side, one wall segment: the prism
    between the outer polygon (circumscribing the profile's circle, as the other revolved hulls) and the
    polygon VESSEL_WALL further in, at the band's two heights. The segments tile a hollow wall, so a thumb
    can press on the inside while the fingers press on the outside (a rim pinch); MJX collides convex meshes
    with the hand's capsules and the table plane."""
    prof = vessel_collision_profile(kind, p)
    rb, z0 = prof[0]
    t = min(VESSEL_WALL, 0.5 * rb)
    parts = [_hull_vertices([(rb, z0), (rb, z0 + t)])]
    n = N_SIDES
    for (r0, za), (r1, zb) in zip(prof[:-1], prof[1:]):
        outer0, outer1 = _ring(r0, za, n), _ring(r1, zb, n)
        inner0, inner1 = _ring(r0 - t, za, n), _ring(r1 - t, zb, n)
        for j in range(n):
            k = (j + 1) % n
            parts.append(np.stack([outer0[j], outer0[k], outer1[j], outer1[k],
                                   inner0[j], inner0[k], inner1[j], inner1[k]]))
    return parts


def _vessel_part_volumes(kind: str, p: dict[str, float]) -> np.ndarray:
    """Volumes (m^3) of :func:`_vessel_collision_parts`, in order: the base prism, then each wall segment as
    1 / N_SIDES of the difference of the outer and inner polygon frusta of its band (exact: both ends of a
    band are similar regular polygons), so the mass splits as a uniform-density hollow vessel's."""
    prof = vessel_collision_profile(kind, p)
    rb, _ = prof[0]
    t = min(VESSEL_WALL, 0.5 * rb)
    n = N_SIDES
    area = lambda r: n * r * r * math.tan(math.pi / n)      # polygon circumscribing a circle of radius r
    frustum = lambda ra, rb_, h: h / 3.0 * (area(ra) + area(rb_) + math.sqrt(area(ra) * area(rb_)))
    vols = [area(rb) * t]
    for (r0, za), (r1, zb) in zip(prof[:-1], prof[1:]):
        v = (frustum(r0, r1, zb - za) - frustum(r0 - t, r1 - t, zb - za)) / n
        vols.extend([v] * n)
    return np.asarray(vols)


def _cup_handle_reach(spec: ObjectSpec) -> float:
    return 0.45 * spec.params["height"]


# ----------------------------------------------------------------------------------------------------------
# MjSpec builders


def add_material(mjspec, name: str, rgba, rgba2, texture: str) -> None:
    """Adds the material ``{name}_mat`` (and its texture ``{name}_tex`` unless ``texture`` is "none") of a surface
    coloured ``rgba`` (4 floats in [0, 1]) to ``mjspec``, with ``rgba2`` the second colour of a ``texture`` from
    :data:`TEXTURES`: "checker" squares (4 x 4 per face), a "gradient", or "noise" speckles (15 %) on the flat
    colour. Textures are 64 x 64; specular and shininess 0.3. Colours are rounded to 9 significant digits."""
    if texture not in TEXTURES:
        raise ValueError(f"unknown texture {texture!r}; expected one of {TEXTURES}")
    if texture == "none":
        mjspec.add_material(name=f"{name}_mat", rgba=rounded(rgba, 9), specular=0.3, shininess=0.3)
        return
    B = mujoco.mjtBuiltin
    rgb1, rgb2 = rounded(tuple(rgba)[:3], 9), rounded(tuple(rgba2)[:3], 9)
    tex = mjspec.add_texture(name=f"{name}_tex", type=mujoco.mjtTexture.mjTEXTURE_2D, width=64, height=64)
    if texture == "checker":
        tex.builtin, tex.rgb1, tex.rgb2, rep = B.mjBUILTIN_CHECKER, rgb1, rgb2, [4.0, 4.0]
    elif texture == "gradient":
        tex.builtin, tex.rgb1, tex.rgb2, rep = B.mjBUILTIN_GRADIENT, rgb1, rgb2, [1.0, 1.0]
    else:  # noise: flat colour with random speckles of the second colour
        tex.builtin, tex.rgb1, tex.rgb2, rep = B.mjBUILTIN_FLAT, rgb1, rgb1, [1.0, 1.0]
        tex.mark, tex.markrgb, tex.random = mujoco.mjtMark.mjMARK_RANDOM, rgb2, 0.15
    mat = mjspec.add_material(name=f"{name}_mat", texrepeat=rep, rgba=[1.0, 1.0, 1.0, 1.0], specular=0.3,
                              shininess=0.3)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"{name}_tex"


def _add_meshes(mjspec, spec: ObjectSpec, name: str) -> None:
    """The object's meshes (collision parts / hull, then the visual shell), vertices rounded to 9 digits."""
    p = spec.params

    def hull(mname, verts):
        mjspec.add_mesh(name=mname, uservert=rounded(verts, 9))

    def vis_mesh(mname, profile):
        v, f, uv = _revolve_surface(profile)
        mjspec.add_mesh(name=mname, uservert=rounded(v, 9), userface=[int(i) for i in np.ravel(f)],
                        usertexcoord=rounded(uv, 9), inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)

    if spec.kind in ("cup", "bowl"):
        for i, verts in enumerate(_vessel_collision_parts(spec.kind, p)):
            hull(f"{name}_part{i}", verts)
    if spec.kind == "cup":
        vis_mesh(f"{name}_shell", _wall(p, thickness=min(0.004, 0.1 * p["radius_bottom"])))
    elif spec.kind == "bowl":
        outer = _bowl_outer(p)
        th = min(0.004, 0.1 * p["radius_bottom"])
        inner = [(max(r - th, 1e-4), z + th * (1.0 - i / (len(outer) - 1))) for i, (r, z) in enumerate(outer)]
        inner[-1] = (outer[-1][0] - th, outer[-1][1])
        profile = [(0.0, outer[0][1])] + outer + inner[::-1] + [(0.0, inner[0][1])]
        vis_mesh(f"{name}_shell", profile)
    elif spec.kind == "bottle":
        r, h, rn, ln, ls = p["radius"], p["height"], p["neck_radius"], p["neck_length"], p["shoulder_length"]
        z0, zs = -h / 2, h / 2 - ln - ls
        # Collision: body + shoulder as one convex hull (the shoulder narrows to the neck radius); the neck
        # is a capsule.
        hull(f"{name}_hull", _hull_vertices([tuple(v) for v in bottle_collision_profile(p)], BOTTLE_SIDES))
        fine = [(rn + (r - rn) * math.cos(0.5 * math.pi * s), zs + ls * s) for s in np.linspace(0, 1, 8)]
        vis_mesh(f"{name}_shell", [(0.0, z0), (r, z0)] + fine + [(rn, h / 2), (0.0, h / 2)])
    elif spec.kind == "can":
        hh = p["height"] / 2
        hull(f"{name}_hull", _hull_vertices([(p["radius"], -hh), (p["radius"], hh)]))


def add_object_assets(mjspec, spec: ObjectSpec, name: str) -> None:
    """Adds the meshes, texture and material the body of :func:`add_object_body` named ``name`` refers to
    (asset names get the prefix ``{name}_``).

    Raises:
      ValueError: empty name or one with characters unsafe in MJCF names.
    """
    _check_name(name)
    _add_meshes(mjspec, spec, name)
    add_material(mjspec, name, spec.rgba, spec.rgba2, spec.texture)


def _check_name(name: str) -> None:
    if not isinstance(name, str) or not name or any(c in name for c in "\"'<>& \t\n"):
        raise ValueError(f"object name must be a non-empty string without quotes, spaces or <>&, got {name!r}")


def _vec(x, n: int, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be {n} finite numbers, got {x!r}")
    return a


def _geoms(spec: ObjectSpec, name: str) -> tuple[list, list]:
    """``(collision, visual)`` geom attributes (type, size, pose, mesh) of the object's body; sizes rounded to 6
    significant digits, capsule ends to 9."""
    G = mujoco.mjtGeom
    p = spec.params
    r6 = lambda x: rounded1(x, 6)  # noqa: E731
    cols: list[dict] = []   # type-and-size of the collision geoms; the mass is split over them
    vis: list[dict] = []    # visual geoms (their own attributes)

    if spec.kind == "cube":
        e = rounded([p["edge"] / 2] * 3, 9)
        cols.append(dict(type=G.mjGEOM_BOX, size=e))
        vis.append(dict(type=G.mjGEOM_BOX, size=e))
    elif spec.kind == "ball":
        cols.append(dict(type=G.mjGEOM_SPHERE, size=[r6(p["radius"]), 0, 0]))
        vis.append(dict(type=G.mjGEOM_SPHERE, size=[r6(p["radius"]), 0, 0]))
    elif spec.kind == "can":
        r, hh = p["radius"], p["height"] / 2
        cols.append(dict(type=G.mjGEOM_MESH, meshname=f"{name}_hull"))
        vis.append(dict(type=G.mjGEOM_CYLINDER, size=[r6(r), r6(hh - 0.002), 0]))
        # Rolled rims at both ends, slightly narrower, as on a real can.
        for z in (hh - 0.001, -(hh - 0.001)):
            vis.append(dict(type=G.mjGEOM_CYLINDER, size=[r6(r * 0.94), 0.001, 0], pos=[0, 0, r6(z)]))
    elif spec.kind == "cup":
        cols.extend(dict(type=G.mjGEOM_MESH, meshname=f"{name}_part{i}") for i in range(_vessel_num_parts("cup")))
        vis.append(dict(type=G.mjGEOM_MESH, meshname=f"{name}_shell"))
        # Handle: a "C" of capsules in the xz-plane on the +x side.
        h, rt, rb = p["height"], p["radius_top"], p["radius_bottom"]
        reach = _cup_handle_reach(spec)
        tube = 0.0055
        za, zb = 0.3 * h, -0.25 * h
        x_wall = lambda z: rb + (rt - rb) * (z + h / 2) / h - 0.002  # noqa: E731
        pts = [(x_wall(za), za), (x_wall(za) + 0.6 * reach, za + 0.02 * h), (x_wall(0.0) + reach - tube, 0.02 * h),
               (x_wall(zb) + 0.6 * reach, zb - 0.02 * h), (x_wall(zb), zb)]
        for k in range(len(pts) - 1):
            (x1, z1), (x2, z2) = pts[k], pts[k + 1]
            vis.append(dict(type=G.mjGEOM_CAPSULE, size=[r6(tube), 0, 0], fromto=rounded([x1, 0, z1, x2, 0, z2], 9)))
    elif spec.kind == "bowl":
        cols.extend(dict(type=G.mjGEOM_MESH, meshname=f"{name}_part{i}") for i in range(_vessel_num_parts("bowl")))
        vis.append(dict(type=G.mjGEOM_MESH, meshname=f"{name}_shell"))
    elif spec.kind == "bottle":
        r, h, rn, ln = p["radius"], p["height"], p["neck_radius"], p["neck_length"]
        cols.append(dict(type=G.mjGEOM_MESH, meshname=f"{name}_hull"))
        # Neck capsule: its top cap ends flush with the bottle's top.
        z_top = h / 2 - rn
        z_bot = h / 2 - ln - 0.5 * rn
        cols.append(dict(type=G.mjGEOM_CAPSULE, size=[r6(rn), 0, 0], fromto=[0, 0, r6(z_bot), 0, 0, r6(z_top)]))
        vis.append(dict(type=G.mjGEOM_MESH, meshname=f"{name}_shell"))
        cap_h = min(0.012, 0.5 * ln)
        vis.append(dict(type=G.mjGEOM_CYLINDER, size=[r6(rn * 1.12), r6(cap_h / 2), 0], pos=[0, 0, r6(h / 2 - cap_h / 2)],
                        rgba=rounded(spec.rgba2, 9), material=""))
    return cols, vis


def add_object_body(parent, spec: ObjectSpec, name: str, pos, quat=None, *, contype: int = 1,
                    conaffinity: int = 1, condim: int = 4, solref=None):
    """Adds the object's body (with a free joint ``{name}_free``) as a child of ``parent`` (an ``MjsBody``,
    e.g. ``mjspec.worldbody``); the spec must also hold :func:`add_object_assets` of the same ``name``.

    Args:
      parent: the ``mujoco.MjsBody`` the body goes into.
      spec: the object.
      name: body name (unique in the model).
      pos: [3] body position in the parent frame (metres); use ``object_rest_z`` for z. Rounded to 9 digits.
      quat: optional [4] MuJoCo (w, x, y, z) orientation; normalized here, rounded to 9 digits.
      contype, conaffinity: collision bitmasks of the collision geoms (prune pairs for MJX through these).
      condim: contact dimensionality of the collision geoms (1, 3, 4 or 6; 4 adds torsional friction).
      solref: optional MuJoCo solref of the collision geoms: 2 numbers or their text ("0.02 1").

    Returns:
      the new ``mujoco.MjsBody``. Collision geoms ``{name}_col{i}`` (group 3, carrying the mass, split by
      volume), visual geoms ``{name}_vis{i}`` (group 2, no contacts, no mass), a site ``{name}_center``
      at the origin (group 5). Sizes, positions and masses are rounded to 6 significant digits, vectors
      (box sizes, capsule ends, colours, friction) to 9.

    Raises:
      ValueError: bad name, pos/quat not finite of the right length, zero quaternion, bad condim.
    """
    _check_name(name)
    p3 = _vec(pos, 3, "pos")
    q = None
    if quat is not None:
        q = _vec(quat, 4, "quat")
        nq = np.linalg.norm(q)
        if nq < 1e-12:
            raise ValueError("quat must be non-zero")
        q = rounded(q / nq, 9)
    if condim not in (1, 3, 4, 6):
        raise ValueError(f"condim must be 1, 3, 4 or 6, got {condim}")
    sr = [float(v) for v in solref.split()] if isinstance(solref, str) else solref
    p = spec.params
    body = parent.add_body(name=name, pos=rounded(p3, 9))
    if q is not None:
        body.quat = q
    body.add_freejoint(name=f"{name}_free")
    cols, vis = _geoms(spec, name)
    if spec.kind == "bottle":
        masses = _bottle_mass_split(spec)
    elif spec.kind in ("cup", "bowl"):
        vol = _vessel_part_volumes(spec.kind, p)
        masses = list(spec.mass * vol / vol.sum())
    else:
        masses = [spec.mass]
    # Collision geoms: hidden group 3, share the mass; rgba kept so debug renders of group 3 look right.
    col = dict(contype=int(contype), conaffinity=int(conaffinity), condim=condim, friction=rounded(spec.friction, 9),
               group=3, rgba=rounded(spec.rgba, 9))
    if sr is not None:
        col["solref"] = [float(v) for v in sr]
    for i, (c, m) in enumerate(zip(cols, masses)):
        body.add_geom(name=f"{name}_col{i}", mass=rounded1(m, 6), **c, **col)
    for i, v in enumerate(vis):
        look = dict(contype=0, conaffinity=0, group=2, mass=0.0, material=f"{name}_mat")
        look.update(v)
        body.add_geom(name=f"{name}_vis{i}", **look)
    site = body.add_site(name=f"{name}_center", group=5)
    site.size[0] = 0.002
    return body


def add_object(mjspec, spec: ObjectSpec, name: str, pos, quat=None, **body_kwargs):
    """Adds the object (:func:`add_object_assets` and :func:`add_object_body` under the world body) to
    ``mjspec``; ``body_kwargs`` go to :func:`add_object_body`. Returns the body."""
    add_object_assets(mjspec, spec, name)
    return add_object_body(mjspec.worldbody, spec, name, pos, quat, **body_kwargs)


def _bottle_mass_split(spec: ObjectSpec) -> list[float]:
    # Split the mass over body hull and neck capsule by approximate volume (cylinder vs. capsule).
    p = spec.params
    v_body = math.pi * p["radius"] ** 2 * (p["height"] - p["neck_length"])
    v_neck = math.pi * p["neck_radius"] ** 2 * p["neck_length"]
    f = v_body / (v_body + v_neck)
    return [spec.mass * f, spec.mass * (1 - f)]


def object_spec(spec: ObjectSpec, name: str = "object", pos=None, quat=None, *, floor: bool = True,
                **body_kwargs) -> mujoco.MjSpec:
    """Standalone model of the object (upright at rest on a floor plane at z = 0 unless ``pos`` is given) and,
    if ``floor``, the plane (2 m x 2 m), lit from 2 m above. For tests and quick looks; ``body_kwargs`` go to
    :func:`add_object_body`."""
    if pos is None:
        pos = (0.0, 0.0, object_rest_z(spec))
    mjspec = mujoco.MjSpec()
    mjspec.modelname = name
    add_object_assets(mjspec, spec, name)
    mjspec.worldbody.add_light(pos=[0, 0, 2], dir=[0, 0, -1])
    if floor:
        mjspec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.05],
                                  rgba=[0.5, 0.5, 0.5, 1])
    add_object_body(mjspec.worldbody, spec, name, pos, quat, **body_kwargs)
    return mjspec


def object_mjcf(spec: ObjectSpec, name: str = "object", pos=None, quat=None, *, floor: bool = True,
                **body_kwargs) -> str:
    """MJCF text of :func:`object_spec` (MuJoCo's writer: numbers to 6 significant digits)."""
    return object_spec(spec, name, pos, quat, floor=floor, **body_kwargs).to_xml()


def yaw_quat(yaw: float) -> tuple:
    """MuJoCo quaternion (w, x, y, z) of a rotation by ``yaw`` radians about the world z axis (how an object
    stands on the table)."""
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
