"""The depth image a Kinect v2-like time-of-flight camera reports for a rendered (perfect) z-depth image.

:func:`corrupt_depth` applies, in this order, the effects of a :class:`~jaxhand.world.sensor.config.SensorConfig`
(each documented there with its source): the invalid / flying edge band at depth discontinuities and the
grazing-angle cut-off (both found on the true depth), lateral noise (each pixel takes its reading, or its
missing one, from a jittered position), random dropouts, the axial
noise (growing with range, incidence angle and distance from the image centre), the range-proportional bias and
the millimetre quantization. Vectorised NumPy; geometry helpers :func:`incidence_angle` and
:func:`discontinuities` are public for tests and for perception.
"""
from __future__ import annotations

import math

import numpy as np

from jaxhand.world import camera as cam
from jaxhand.world.sensor.config import SensorConfig

__all__ = ["corrupt_depth", "incidence_angle", "discontinuities", "dilate", "border_radius"]


def _smooth_side(pts: np.ndarray, valid: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """The one-sided difference of ``pts`` [H, W, 3] along ``axis`` whose depth step is the smaller (the
    smoother side: a pixel at the lip of a thin rim or at a silhouette takes the surface it belongs to, not the
    jump), and where it exists (both pixels of that side have a reading)."""
    n = pts.shape[axis]
    fwd = np.full(pts.shape, np.inf)
    bwd = np.full(pts.shape, np.inf)
    sl = lambda a, b: tuple([slice(None)] * axis + [slice(a, b)])  # noqa: E731
    fwd[sl(0, n - 1)] = pts[sl(1, n)] - pts[sl(0, n - 1)]
    bwd[sl(1, n)] = pts[sl(1, n)] - pts[sl(0, n - 1)]
    okf = np.zeros(valid.shape, bool)
    okb = np.zeros(valid.shape, bool)
    okf[sl(0, n - 1)] = valid[sl(1, n)] & valid[sl(0, n - 1)]
    okb[sl(1, n)] = okf[sl(0, n - 1)]
    sf = np.where(okf, np.abs(fwd[..., 2]), np.inf)
    sb = np.where(okb, np.abs(bwd[..., 2]), np.inf)
    use_f = sf <= sb
    diff = np.where(use_f[..., None], fwd, bwd)
    return np.where(np.isfinite(diff), diff, 0.0), okf | okb


def incidence_angle(depth: np.ndarray, intr: cam.Intrinsics) -> np.ndarray:
    """[H, W] float64 radians between each pixel's surface normal and its viewing ray; the normal from the
    one-sided differences to the smoother neighbour along each image axis (:func:`_smooth_side`); 0 where the
    pixel has no reading or no neighbour with one along an axis."""
    pts, valid = cam.depth_to_points(depth, intr)
    du, oku = _smooth_side(pts, valid, 1)
    dv, okv = _smooth_side(pts, valid, 0)
    n = np.cross(du, dv)
    nn = np.linalg.norm(n, axis=-1)
    rn = np.linalg.norm(pts, axis=-1)
    cos = np.abs(np.sum(n * pts, axis=-1)) / np.maximum(nn * rn, 1e-12)
    theta = np.arccos(np.clip(cos, 0.0, 1.0))
    return np.where(valid & oku & okv & (nn > 0), theta, 0.0)


def _miss(z: np.ndarray, pred_w: np.ndarray) -> np.ndarray:
    """|z - 1 / pred_w|, inf where the prediction is missing (a neighbour without a reading) or behind the camera."""
    with np.errstate(divide="ignore", invalid="ignore"):
        m = np.abs(z - 1.0 / pred_w)
    return np.where(np.isfinite(m) & (pred_w > 0), m, np.inf)


def discontinuities(depth: np.ndarray, jump: float) -> np.ndarray:
    """[H, W] bool: both pixels of every 4-neighbour pair across a depth discontinuity, and pixels with a reading
    beside one without.

    A pair (i, i+1) along a row or column is a discontinuity when its depth step exceeds ``jump`` metres and
    neither side's surface, extended linearly in inverse depth (exact for any plane) from the pixel beyond it,
    predicts the other pixel to within ``jump``: a steep but continuous surface (the far table or floor) is no
    discontinuity, an object's silhouette against what lies behind it is.
    """
    d = np.asarray(depth, np.float64)
    valid = d > 0
    with np.errstate(divide="ignore"):
        w = np.where(valid, 1.0 / np.where(valid, d, 1.0), np.nan)
    out = np.zeros(d.shape, bool)
    for axis in (0, 1):
        dm, wm, vm = (np.moveaxis(x, axis, 0) for x in (d, w, valid))
        om = np.moveaxis(out, axis, 0)  # a view: writes go to out
        fwd = np.full(dm[:-1].shape, np.inf)
        bwd = np.full(dm[:-1].shape, np.inf)
        fwd[1:] = _miss(dm[2:], 2 * wm[1:-1] - wm[:-2])  # pair i from pixels i-1, i
        bwd[:-1] = _miss(dm[:-2], 2 * wm[1:-1] - wm[2:])  # pair i from pixels i+1, i+2
        pair = (np.abs(dm[1:] - dm[:-1]) > jump) & (np.minimum(fwd, bwd) > jump)
        pair |= vm[1:] != vm[:-1]
        om[1:] |= pair
        om[:-1] |= pair
    return out & valid


def dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """``mask`` grown by ``radius`` pixels (Chebyshev distance; a square structuring element)."""
    out = np.asarray(mask, bool).copy()
    for _ in range(int(radius)):
        g = out.copy()
        g[1:] |= out[:-1]
        g[:-1] |= out[1:]
        h = g.copy()
        h[:, 1:] |= g[:, :-1]
        h[:, :-1] |= g[:, 1:]
        out = h
    return out


def border_radius(intr: cam.Intrinsics) -> np.ndarray:
    """[H, W] distance of each pixel centre from the principal point over that of the farthest corner (0..1)."""
    uv = cam.pixel_grid(intr.height, intr.width)
    du, dv = uv[..., 0] - intr.cx, uv[..., 1] - intr.cy
    corner = max(math.hypot(x - intr.cx, y - intr.cy) for x in (0, intr.width) for y in (0, intr.height))
    return np.hypot(du, dv) / corner


def _lateral_index(shape, sigma: float, rng) -> tuple[np.ndarray, np.ndarray] | None:
    """Row and column each pixel samples from: its own jittered by N(0, sigma) pixels, rounded (None if sigma 0)."""
    h, w = shape
    if sigma <= 0:
        return None
    rows = np.clip(np.rint(np.arange(h)[:, None] + sigma * rng.standard_normal((h, w))), 0, h - 1).astype(np.intp)
    cols = np.clip(np.rint(np.arange(w)[None, :] + sigma * rng.standard_normal((h, w))), 0, w - 1).astype(np.intp)
    return rows, cols


def _neighbourhood_range(d: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Min and max depth with a reading in each pixel's 3 x 3 neighbourhood (the pixel itself included)."""
    big = np.where(valid, d, np.inf)
    small = np.where(valid, d, -np.inf)
    pb = np.pad(big, 1, constant_values=np.inf)
    ps = np.pad(small, 1, constant_values=-np.inf)
    h, w = d.shape
    lo = np.min([pb[i:i + h, j:j + w] for i in range(3) for j in range(3)], axis=0)
    hi = np.max([ps[i:i + h, j:j + w] for i in range(3) for j in range(3)], axis=0)
    return lo, hi


def _edge_band(d: np.ndarray, cfg: SensorConfig, rng) -> tuple[np.ndarray, np.ndarray]:
    """(invalid [H, W] bool, the depth with flying pixels written in) of the edge band around discontinuities."""
    valid = d > 0
    if cfg.edge_band_px <= 0:
        return np.zeros(d.shape, bool), d
    band = dilate(discontinuities(d, cfg.edge_jump_m), int(cfg.edge_band_px) - 1) & valid
    if cfg.flying_fraction <= 0:
        return band, d
    lo, hi = _neighbourhood_range(d, valid)
    flying = band & (rng.random(d.shape) < cfg.flying_fraction) & np.isfinite(lo) & (hi > lo)
    span = np.where(np.isfinite(lo) & np.isfinite(hi), hi - lo, 0.0)
    mixed = np.where(np.isfinite(lo), lo, 0.0) + rng.random(d.shape) * span
    return band & ~flying, np.where(flying, mixed, d)


def corrupt_depth(depth: np.ndarray, intr: cam.Intrinsics, cfg: SensorConfig, rng: np.random.Generator) -> np.ndarray:
    """The depth a sensor configured by ``cfg`` reports for the true z-depth ``depth``.

    Args:
      depth: [H, W] float z-depth in metres, 0 = no reading (a :class:`~jaxhand.world.scene.RenderOutput`'s).
      intr: the camera's intrinsics (size H x W).
      cfg: the sensor; ``cfg.is_ideal`` returns ``depth`` itself.
      rng: the frame's generator (what it draws depends only on the config and the image size).

    Returns: [H, W] float32 metres, 0 = no reading.

    Raises: ValueError / TypeError on a depth that is not a 2-D float image of the intrinsics' size, or a bad
    config.
    """
    cfg.validate()
    d0 = cam._check_depth(depth, intr)
    if cfg.is_ideal:
        return depth
    d0 = np.where(np.isfinite(d0) & (d0 > 0), d0, 0.0).astype(np.float64)
    theta = incidence_angle(d0, intr)
    invalid, d = _edge_band(d0, cfg, rng)
    invalid |= ~(d0 > 0) | (theta > math.radians(cfg.grazing_max_deg))
    # lateral noise moves where each pixel's reading (and its edge band) comes from, not the edges themselves
    idx = _lateral_index(d.shape, cfg.lateral_sigma_px, rng)
    if idx is not None:
        d, theta, invalid = d[idx], theta[idx], invalid[idx]
    if cfg.dropout_prob > 0:
        invalid |= rng.random(d.shape) < cfg.dropout_prob
    sigma = cfg.axial_sigma_m(d, theta) * (1.0 + cfg.border_noise_gain * border_radius(intr) ** 2)
    if np.any(sigma > 0):
        d = d + sigma * rng.standard_normal(d.shape)
    d = d + 1e-3 * cfg.bias_mm_per_m * d
    if cfg.quantization_m > 0:
        d = np.rint(d / cfg.quantization_m) * cfg.quantization_m
    return np.where(invalid | (d <= 0), 0.0, d).astype(np.float32)
