"""The colour image a Kinect v2-like RGB camera, registered to its depth camera, reports for a rendered one:
white balance, blur, a sub-pixel misregistration against the depth, and noise (:func:`corrupt_colour`; each
parameter documented in :class:`~jaxhand.world.sensor.config.SensorConfig`). Vectorised NumPy."""
from __future__ import annotations

import math

import numpy as np

from jaxhand.world.sensor.config import SensorConfig

__all__ = ["corrupt_colour", "gaussian_blur", "shift_image"]


def gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """[H, W, C] float64 ``img`` blurred by a separable Gaussian of ``sigma`` pixels (radius ceil(3 sigma), the
    border replicated); sigma 0 returns a float64 copy."""
    x = np.asarray(img, np.float64)
    if sigma <= 0:
        return x.copy()
    r = max(1, int(math.ceil(3 * sigma)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    for axis in (0, 1):
        pad = [(0, 0)] * x.ndim
        pad[axis] = (r, r)
        p = np.pad(x, pad, mode="edge")
        n = x.shape[axis]
        x = sum(w * np.take(p, np.arange(i, i + n), axis=axis) for i, w in enumerate(k))
    return x


def shift_image(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """[H, W, C] float64: out[v, u] = img[v - dy, u - dx] (content moves by (+dx, +dy) pixels), bilinear, the
    border replicated."""
    x = np.asarray(img, np.float64)
    h, w = x.shape[:2]
    u = np.clip(np.arange(w) - dx, 0, w - 1)
    v = np.clip(np.arange(h) - dy, 0, h - 1)
    u0, v0 = np.floor(u).astype(np.intp), np.floor(v).astype(np.intp)
    u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
    fu, fv = (u - u0)[None, :, None], (v - v0)[:, None, None]
    top = x[v0][:, u0] * (1 - fu) + x[v0][:, u1] * fu
    bot = x[v1][:, u0] * (1 - fu) + x[v1][:, u1] * fu
    return top * (1 - fv) + bot * fv


def corrupt_colour(rgb: np.ndarray, cfg: SensorConfig, rng: np.random.Generator) -> tuple[np.ndarray, tuple]:
    """The colour image the sensor reports for the rendered ``rgb``.

    Args: rgb [H, W, 3] uint8; cfg the sensor (``cfg.is_ideal`` returns ``rgb`` itself); rng the frame's generator.

    Returns: ([H, W, 3] uint8, (dx, dy) the misregistration in pixels, colour content moved by it against the
    depth).

    Raises: ValueError on an image that is not [H, W, 3] uint8.
    """
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"rgb must be [H, W, 3] uint8, got {a.shape} {a.dtype}")
    if cfg.is_ideal:
        return rgb, (0.0, 0.0)
    x = a.astype(np.float64)
    if cfg.white_balance_sd > 0:
        x = x * (1.0 + cfg.white_balance_sd * rng.standard_normal(3))
    x = gaussian_blur(x, cfg.blur_sigma_px)
    dx = dy = 0.0
    if cfg.registration_px > 0:
        r = cfg.registration_px * math.sqrt(rng.random())
        phi = 2 * math.pi * rng.random()
        dx, dy = r * math.cos(phi), r * math.sin(phi)
        x = shift_image(x, dx, dy)
    if cfg.rgb_noise > 0:
        x = x + cfg.rgb_noise * rng.standard_normal(x.shape)
    return np.clip(np.rint(x), 0, 255).astype(np.uint8), (dx, dy)
