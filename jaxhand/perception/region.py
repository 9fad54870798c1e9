"""A detection box's pixels as world rays and heights, and how well a fitted object explains the box (host-side
NumPy): what the cube-face, bottle and vessel fits (:mod:`.face`, :mod:`.bottle`, :mod:`.vessel`) share.

:func:`crop` turns the pixels of a box (widened by a margin) into their z-depth, their world ray per unit depth and
a noise-robust height (:func:`local_median`); :func:`explained_iou` scores a candidate object by the IoU of the box
of the pixels it explains with the detection box (:func:`box_iou`).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from jaxhand.world.camera import Intrinsics, pixel_grid

__all__ = ["Crop", "crop", "local_median", "box_iou", "explained_iou"]


class Crop(NamedTuple):
    """The pixels of a box widened by a margin: centres ``uv`` [n, 2], z-depth ``d`` [n] (0 = none), world ray
    per unit z-depth ``ray`` [n, 3], camera centre ``t`` [3], local median of the seen points' world z ``z`` [n]
    (NaN = none), and whether each lies in the box itself (``in_box`` [n])."""

    uv: np.ndarray
    d: np.ndarray
    ray: np.ndarray
    t: np.ndarray
    z: np.ndarray
    in_box: np.ndarray


def local_median(z: np.ndarray, radius: int) -> np.ndarray:
    """The lower median of each pixel's (2 ``radius`` + 1)^2 window of ``z`` [h, w] over the entries that are not
    NaN (NaN where the pixel is NaN): a height robust to the sensor's noise, flying pixels and dropouts, which
    keeps a straight edge where it is."""
    if radius <= 0:
        return z
    h, w = z.shape
    p = np.pad(z, radius, constant_values=np.nan)
    win = np.stack([p[a:a + h, b:b + w] for a in range(2 * radius + 1) for b in range(2 * radius + 1)])
    count = np.sum(~np.isnan(win), axis=0)
    srt = np.sort(win, axis=0)  # NaN last
    med = np.take_along_axis(srt, np.maximum(count - 1, 0)[None] // 2, axis=0)[0]
    return np.where(np.isnan(z), np.nan, med)


def crop(depth, intr: Intrinsics, T_world_cam, box, margin: float, smooth_px: int) -> Crop:
    """:class:`Crop` of ``box`` [4] xyxy pixels widened by ``margin`` of its longer side, clipped to the image."""
    b = np.asarray(box, np.float64)
    m = margin * max(b[2] - b[0], b[3] - b[1])
    j0, i0 = max(int(math.floor(b[0] - m)), 0), max(int(math.floor(b[1] - m)), 0)
    j1, i1 = min(int(math.ceil(b[2] + m)), intr.width), min(int(math.ceil(b[3] + m)), intr.height)
    T = np.asarray(T_world_cam, np.float64)
    uv = pixel_grid(intr.height, intr.width)[i0:i1, j0:j1].reshape(-1, 2).astype(np.float64)
    d = np.asarray(depth)[i0:i1, j0:j1].astype(np.float64)
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0).reshape(-1)
    ray = np.stack([(uv[:, 0] - intr.cx) / intr.fx, (uv[:, 1] - intr.cy) / intr.fy, np.ones(len(uv))], 1) @ T[:3, :3].T
    t = T[:3, 3]
    z = np.where(d > 0, t[2] + d * ray[:, 2], np.nan)
    z = local_median(z.reshape(i1 - i0, j1 - j0), smooth_px).reshape(-1)
    in_box = (uv[:, 0] >= b[0]) & (uv[:, 0] <= b[2]) & (uv[:, 1] >= b[1]) & (uv[:, 1] <= b[3])
    return Crop(uv, d, ray, t, z, in_box)


def box_iou(a, b) -> float:
    """IoU of two ``[4]`` xyxy pixel boxes (0 when the union is empty)."""
    iw = max(min(a[2], b[2]) - max(a[0], b[0]), 0.0)
    ih = max(min(a[3], b[3]) - max(a[1], b[1]), 0.0)
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def explained_iou(uv: np.ndarray, inside: np.ndarray, box, trim: float, min_pixels: int = 8):
    """How well the pixels ``uv[inside]`` (``[n, 2]`` pixel centres a candidate object explains) account for
    detection ``box``: the IoU of their box, ``trim`` percent of their coordinates left out at each end (a few
    stray points), with ``box``; None when fewer than ``min_pixels`` are explained."""
    if inside.sum() < min_pixels:
        return None
    lo, hi = np.percentile(uv[inside], trim, axis=0), np.percentile(uv[inside], 100 - trim, axis=0)
    return box_iou(box, (lo[0], lo[1], hi[0] + 1, hi[1] + 1))
