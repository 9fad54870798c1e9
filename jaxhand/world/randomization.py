"""What a randomized tabletop scene varies in its looks, and the ranges it draws from.

:class:`Randomization` (the ``randomization`` field of :class:`jaxhand.world.scene.SceneConfig`) holds every range
the scene sampler draws the looks from: the table's, floor's and wall's colours and textures, the lights' placement,
intensity and colour, the objects' colours and textures, and the distractors (:mod:`jaxhand.world.distractors`).
The scene's other random parts have their ranges in ``SceneConfig`` (number of objects and lights, placement) and
``CameraConfig`` (camera distance, elevation, azimuth and aim: the camera's height and tilt).

Conventions: colours are RGB in [0, 1] as MJCF takes them; ``(lo, hi)`` is a range drawn uniformly; lengths are
metres in the world frame (z up, the table centred on the z axis); light intensities are MuJoCo's diffuse and
ambient factors per channel (0 = dark, 1 = full); colour temperatures are kelvin. A knob that is off (probability 0,
``light_temperature_k`` None, no distractors, a texture probability vector with one 1) draws no random number, so
switching knobs off gives the scenes of :data:`DEFAULT` seed for seed.

:data:`DEFAULT` is the default world; :data:`RANDOMIZED` is the world for training a detector on what it must not rely
on (``python -m jaxhand render-dataset --world randomized``).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxhand.world.objects import COLOUR_JITTER, TEXTURE_P, TEXTURES

TABLE_TEXTURES: tuple[str, ...] = ("none", "gradient", "noise", "checker")
"""Textures of the table top and the floor, in the order of ``table_texture_p`` and ``floor_texture_p``."""

TABLE_PALETTE: tuple[tuple[float, float, float], ...] = (
    (0.55, 0.38, 0.22), (0.75, 0.6, 0.42), (0.9, 0.9, 0.88), (0.35, 0.35, 0.38), (0.6, 0.65, 0.7))
"""Table top base colours: two woods, white, dark grey, blue-grey laminate."""

DISTRACTOR_SHAPES: tuple[str, ...] = ("box", "cylinder", "ellipsoid", "pad")
"""Kinds of distractor (:mod:`jaxhand.world.distractors` gives each one's proportions)."""

TEMPERATURE_RANGE_K = (1667.0, 25000.0)
"""Colour temperatures :func:`blackbody_rgb` converts (the range of its Planckian-locus fit)."""


@dataclasses.dataclass(frozen=True)
class Randomization:
    """Ranges of a scene's randomized looks (module docstring: conventions).

    Table top:
      table_palette: base colours, one drawn uniformly. p_table_random_colour: probability that the base colour is
        uniform in the RGB cube instead. table_jitter: standard deviation of Gaussian noise on each channel of the
        base colour (the texture's second colour is 0.75 times the first). table_texture_p: probabilities of
        :data:`TABLE_TEXTURES`.
    Floor and wall (the background):
      floor_grey: range of the floor's grey level, to which Gaussian noise of standard deviation floor_jitter is
        added per channel (the checker's second colour is 0.7 times the first). floor_texture_p: probabilities of
        :data:`TABLE_TEXTURES`. wall_grey, wall_jitter: the same for the wall behind the table and the sky.
    Lights (their number is ``SceneConfig.num_lights``):
      light_x, light_y, light_z: ranges of each light's position (metres). light_aim_jitter: each light points at
        a point uniform in +-this (metres) around the table centre in x and y, on the table top. light_intensity:
        range of each light's diffuse intensity. light_temperature_k: range of each light's colour temperature
        (kelvin, within :data:`TEMPERATURE_RANGE_K`; :func:`blackbody_rgb` gives its colour); None: white light.
      ambient: range of the ambient intensity. headlight: range of the camera headlight's diffuse intensity.
    Objects (:func:`jaxhand.world.objects.sample_object`):
      object_colour_jitter: standard deviation of Gaussian noise on each channel of an object's base colour (a
        palette colour of its class). p_object_random_colour: probability that the base colour is uniform in the
        RGB cube instead. object_texture_p: probabilities of :data:`jaxhand.world.objects.TEXTURES`; distractors
        are textured with the same probabilities.
    Distractors (shapes of none of the classes, :mod:`jaxhand.world.distractors`):
      num_distractors: inclusive (min, max) per scene. distractor_shapes: kinds to draw from, uniformly, of
        :data:`DISTRACTOR_SHAPES`. distractor_half_size: range (metres) of a distractor's half width: the half
        sides of a box, a cylinder's radius, an ellipsoid's longest radius (a pad's half sides are 1.5 times it).
    """

    table_palette: tuple[tuple[float, float, float], ...] = TABLE_PALETTE
    p_table_random_colour: float = 0.0
    table_jitter: float = 0.04
    table_texture_p: tuple[float, float, float, float] = (0.4, 0.2, 0.3, 0.1)
    floor_grey: tuple[float, float] = (0.2, 0.6)
    floor_jitter: float = 0.06
    floor_texture_p: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    wall_grey: tuple[float, float] = (0.5, 0.95)
    wall_jitter: float = 0.05
    light_x: tuple[float, float] = (-1.2, 1.2)
    light_y: tuple[float, float] = (-1.2, 1.0)
    light_z: tuple[float, float] = (1.8, 2.8)
    light_aim_jitter: float = 0.2
    light_intensity: tuple[float, float] = (0.35, 0.8)
    light_temperature_k: tuple[float, float] | None = None
    ambient: tuple[float, float] = (0.15, 0.35)
    headlight: tuple[float, float] = (0.1, 0.35)
    object_colour_jitter: float = COLOUR_JITTER
    p_object_random_colour: float = 0.0
    object_texture_p: tuple[float, float, float, float] = TEXTURE_P
    num_distractors: tuple[int, int] = (0, 0)
    distractor_shapes: tuple[str, ...] = DISTRACTOR_SHAPES
    distractor_half_size: tuple[float, float] = (0.015, 0.05)

    def validate(self) -> None:
        """Raises ValueError naming the first field (``randomization.FIELD``) that is out of its domain."""
        palette = np.asarray(self.table_palette, dtype=np.float64)
        if palette.ndim != 2 or palette.shape[0] < 1 or palette.shape[1] != 3 or not _in_unit(palette):
            raise ValueError(f"randomization.table_palette must be one or more RGB colours in [0, 1], "
                             f"got {self.table_palette!r}")
        for name in ("p_table_random_colour", "p_object_random_colour"):
            v = getattr(self, name)
            if not (_finite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"randomization.{name} must be a probability in [0, 1], got {v!r}")
        for name in ("table_jitter", "floor_jitter", "wall_jitter", "light_aim_jitter", "object_colour_jitter"):
            v = getattr(self, name)
            if not (_finite(v) and v >= 0.0):
                raise ValueError(f"randomization.{name} must be finite and >= 0, got {v!r}")
        _check_probabilities("table_texture_p", self.table_texture_p, TABLE_TEXTURES)
        _check_probabilities("floor_texture_p", self.floor_texture_p, TABLE_TEXTURES)
        _check_probabilities("object_texture_p", self.object_texture_p, TEXTURES)
        for name, bounds in (("floor_grey", (0.0, 1.0)), ("wall_grey", (0.0, 1.0)), ("light_x", (-math.inf, math.inf)),
                             ("light_y", (-math.inf, math.inf)), ("light_z", (0.0, math.inf)),
                             ("light_intensity", (0.0, math.inf)), ("ambient", (0.0, math.inf)),
                             ("headlight", (0.0, math.inf)), ("distractor_half_size", (1e-3, 0.1))):
            _check_range(name, getattr(self, name), *bounds)
        if self.light_temperature_k is not None:
            _check_range("light_temperature_k", self.light_temperature_k, *TEMPERATURE_RANGE_K)
        n = self.num_distractors
        if (len(tuple(n)) != 2 or any(int(v) != v for v in n) or not 0 <= n[0] <= n[1]):
            raise ValueError(f"randomization.num_distractors must be integers 0 <= min <= max, got {n!r}")
        if not self.distractor_shapes and n[1] > 0:
            raise ValueError("randomization.distractor_shapes is empty but num_distractors allows some")
        for s in self.distractor_shapes:
            if s not in DISTRACTOR_SHAPES:
                raise ValueError(f"randomization.distractor_shapes: unknown shape {s!r}; expected of "
                                 f"{DISTRACTOR_SHAPES}")


DEFAULT = Randomization()
"""The default world's looks."""

RANDOMIZED = Randomization(
    p_table_random_colour=0.35, table_jitter=0.08, table_texture_p=(0.3, 0.2, 0.3, 0.2),
    floor_grey=(0.1, 0.8), floor_jitter=0.15, floor_texture_p=(0.25, 0.15, 0.25, 0.35),
    wall_grey=(0.25, 0.95), wall_jitter=0.15,
    light_x=(-1.5, 1.5), light_y=(-1.5, 1.2), light_z=(1.4, 3.0), light_aim_jitter=0.4,
    light_intensity=(0.2, 0.9), light_temperature_k=(2700.0, 9000.0), ambient=(0.08, 0.4), headlight=(0.05, 0.4),
    object_colour_jitter=0.1, p_object_random_colour=0.3,
    num_distractors=(0, 5))
"""The randomized training world's looks: any table colour, coloured and textured floors and walls, lights from
wider positions with wider intensities and 2700-9000 K colour, objects of any colour a third of the time, and up to
five distractors on the table."""


def _finite(v) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def _in_unit(a: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(a)) and np.all(a >= 0.0) and np.all(a <= 1.0))


def _check_range(name: str, v, lo_bound: float, hi_bound: float) -> None:
    ok = isinstance(v, (tuple, list)) and len(v) == 2 and all(_finite(x) for x in v)
    if not (ok and lo_bound <= v[0] <= v[1] <= hi_bound):
        raise ValueError(f"randomization.{name} must be (lo, hi) with {lo_bound:g} <= lo <= hi <= {hi_bound:g}, "
                         f"got {v!r}")


def _check_probabilities(name: str, p, labels: tuple[str, ...]) -> None:
    a = np.asarray(p, dtype=np.float64) if isinstance(p, (tuple, list)) else np.zeros(0)
    if a.shape != (len(labels),) or not np.all(np.isfinite(a)) or np.any(a < 0) \
            or not math.isclose(float(a.sum()), 1.0, abs_tol=1e-9):
        raise ValueError(f"randomization.{name} must be {len(labels)} probabilities of {labels} summing to 1, "
                         f"got {p!r}")


# ----------------------------------------------------------------------------------------------------------
# Light colour


def blackbody_rgb(kelvin: float) -> tuple[float, float, float]:
    """RGB in [0, 1] (sRGB-encoded, its largest channel 1) of a black body at ``kelvin``: the Planckian locus'
    chromaticity (Kim et al. 2002's cubic fit, 1667-25000 K) through CIE XYZ to linear sRGB (D65 white), clipped
    to the gamut. 2700 K is warm orange-white, about 6500 K white, 9000 K bluish.

    Raises: ValueError outside :data:`TEMPERATURE_RANGE_K`."""
    t = float(kelvin)
    if not (_finite(t) and TEMPERATURE_RANGE_K[0] <= t <= TEMPERATURE_RANGE_K[1]):
        raise ValueError(f"colour temperature must be in {TEMPERATURE_RANGE_K} K, got {kelvin!r}")
    if t <= 4000.0:
        x = -0.2661239e9 / t**3 - 0.2343589e6 / t**2 + 0.8776956e3 / t + 0.179910
    else:
        x = -3.0258469e9 / t**3 + 2.1070379e6 / t**2 + 0.2226347e3 / t + 0.240390
    if t <= 2222.0:
        y = -1.1063814 * x**3 - 1.34811020 * x**2 + 2.18555832 * x - 0.20219683
    elif t <= 4000.0:
        y = -0.9549476 * x**3 - 1.37418593 * x**2 + 2.09137015 * x - 0.16748867
    else:
        y = 3.0817580 * x**3 - 5.87338670 * x**2 + 3.75112997 * x - 0.37001483
    xyz = np.array([x / y, 1.0, (1.0 - x - y) / y])
    m = np.array([[3.2406, -1.5372, -0.4986], [-0.9689, 1.8758, 0.0415], [0.0557, -0.2040, 1.0570]])
    lin = np.clip(m @ xyz, 0.0, None)
    lin = lin / lin.max()
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)
    return tuple(float(v) for v in np.clip(srgb / srgb.max(), 0.0, 1.0))


# ----------------------------------------------------------------------------------------------------------
# Appearance


@dataclasses.dataclass(frozen=True)
class Appearance:
    """A scene's looks: table and floor colours and textures, the wall's colour, lights, ambient, headlight.

    Attributes:
      table_rgb, table_rgb2: the table top's colour and its texture's second colour. table_texture: one of
        :data:`TABLE_TEXTURES`.
      floor_rgb, floor_rgb2: the floor checker's (or texture's) two colours. wall_rgb: the wall's and sky's colour.
      lights: per light ``(pos [3], unit direction [3], diffuse intensity)`` (world frame, metres).
      ambient, headlight: intensities of the ambient light and of the camera's headlight.
      light_rgb: per light, the colour its diffuse intensity multiplies; empty: every light white.
      floor_texture: one of :data:`TABLE_TEXTURES`.

    Raises: ValueError if light_rgb is neither empty nor one colour in [0, 1] per light, or a texture is unknown.
    """

    table_rgb: tuple[float, float, float]
    table_rgb2: tuple[float, float, float]
    table_texture: str
    floor_rgb: tuple[float, float, float]
    floor_rgb2: tuple[float, float, float]
    wall_rgb: tuple[float, float, float]
    lights: tuple[tuple[tuple[float, float, float], tuple[float, float, float], float], ...]
    ambient: float
    headlight: float
    light_rgb: tuple[tuple[float, float, float], ...] = ()
    floor_texture: str = "checker"

    def __post_init__(self):
        if self.light_rgb and (len(self.light_rgb) != len(self.lights)
                               or not _in_unit(np.asarray(self.light_rgb, dtype=np.float64).reshape(-1, 3))):
            raise ValueError(f"light_rgb must be empty or one RGB colour in [0, 1] per light ({len(self.lights)}), "
                             f"got {self.light_rgb!r}")
        for name in ("table_texture", "floor_texture"):
            if getattr(self, name) not in TABLE_TEXTURES:
                raise ValueError(f"{name} must be one of {TABLE_TEXTURES}, got {getattr(self, name)!r}")


def _u(rng: np.random.Generator, lo_hi) -> float:
    return float(rng.uniform(lo_hi[0], lo_hi[1]))


def draw_choice(rng: np.random.Generator, p) -> int:
    """Index drawn with probabilities ``p``; a certain outcome (one probability 1) is returned without drawing."""
    p = np.asarray(p, dtype=np.float64)
    certain = np.nonzero(p == 1.0)[0]
    if len(certain) == 1:
        return int(certain[0])
    return int(rng.choice(len(p), p=p))


def draw_base_colour(rng: np.random.Generator, palette, p_random: float) -> np.ndarray:
    """[3] colour: a palette entry drawn uniformly, replaced with probability ``p_random`` by one uniform in the
    RGB cube (no number drawn for that when ``p_random`` is 0)."""
    base = np.asarray(palette[int(rng.integers(len(palette)))], dtype=np.float64)
    if p_random > 0 and rng.random() < p_random:
        base = rng.uniform(0.0, 1.0, 3)
    return base


def sample_appearance(rng: np.random.Generator, cfg) -> Appearance:
    """Draws a scene's looks from ``cfg.randomization`` (``cfg`` a :class:`jaxhand.world.scene.SceneConfig`: its
    ``num_lights`` and ``table_height`` are used too)."""
    r: Randomization = cfg.randomization
    base = np.clip(draw_base_colour(rng, r.table_palette, r.p_table_random_colour) + rng.normal(0, r.table_jitter, 3),
                   0, 1)
    table_texture = TABLE_TEXTURES[draw_choice(rng, r.table_texture_p)]
    floor = np.clip(_u(rng, r.floor_grey) + rng.normal(0, r.floor_jitter, 3), 0, 1)
    floor_texture = TABLE_TEXTURES[draw_choice(rng, r.floor_texture_p)]
    wall = np.clip(_u(rng, r.wall_grey) + rng.normal(0, r.wall_jitter, 3), 0, 1)
    n_lights = int(rng.integers(cfg.num_lights[0], cfg.num_lights[1] + 1))
    lights = []
    j = r.light_aim_jitter
    for _ in range(n_lights):
        pos = np.array([_u(rng, r.light_x), _u(rng, r.light_y), _u(rng, r.light_z)])
        target = np.array([_u(rng, (-j, j)), _u(rng, (-j, j)), cfg.table_height])
        d = (target - pos) / np.linalg.norm(target - pos)
        lights.append((tuple(pos.tolist()), tuple(d.tolist()), _u(rng, r.light_intensity)))
    ambient = _u(rng, r.ambient)
    headlight = _u(rng, r.headlight)
    light_rgb = ()
    if r.light_temperature_k is not None:
        light_rgb = tuple(blackbody_rgb(_u(rng, r.light_temperature_k)) for _ in lights)
    return Appearance(
        table_rgb=tuple(base.tolist()), table_rgb2=tuple(np.clip(base * 0.75, 0, 1).tolist()),
        table_texture=table_texture, floor_rgb=tuple(floor.tolist()),
        floor_rgb2=tuple(np.clip(floor * 0.7, 0, 1).tolist()), wall_rgb=tuple(wall.tolist()),
        lights=tuple(lights), ambient=ambient, headlight=headlight, light_rgb=light_rgb,
        floor_texture=floor_texture)
