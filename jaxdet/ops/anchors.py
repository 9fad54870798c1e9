"""Anchor grids laid out like torchvision's ``AnchorGenerator`` and the RPN's 1x1-conv outputs."""
from __future__ import annotations

from typing import Sequence

import numpy as np


def base_anchors(sizes: Sequence[float], ratios: Sequence[float]) -> np.ndarray:
    """Zero-centred anchors ``[A, 4]`` float32, ``A = len(ratios) * len(sizes)``, ratio-major.

    Anchor ``a = r * len(sizes) + s`` has aspect ratio ``h / w = ratios[r]`` and area ``sizes[s] ** 2``:
    ``w = sizes[s] / sqrt(ratios[r])``, ``h = sizes[s] * sqrt(ratios[r])``, box ``(-w, -h, w, h) / 2``
    rounded half-to-even, computed in float32 exactly as torchvision.

    Raises:
      ValueError: empty or non-positive sizes or ratios.
    """
    sizes_a = np.asarray(sizes, dtype=np.float32).reshape(-1)
    ratios_a = np.asarray(ratios, dtype=np.float32).reshape(-1)
    if sizes_a.size == 0 or ratios_a.size == 0:
        raise ValueError(f"sizes and ratios must be non-empty, got sizes={sizes!r}, ratios={ratios!r}")
    if np.any(~(sizes_a > 0)) or np.any(~(ratios_a > 0)):
        raise ValueError(f"sizes and ratios must be positive, got sizes={sizes!r}, ratios={ratios!r}")
    h_ratios = np.sqrt(ratios_a)
    w_ratios = np.float32(1) / h_ratios
    ws = (w_ratios[:, None] * sizes_a[None, :]).reshape(-1)
    hs = (h_ratios[:, None] * sizes_a[None, :]).reshape(-1)
    base = np.stack([-ws, -hs, ws, hs], axis=1) / np.float32(2)
    return np.round(base).astype(np.float32)


def generate_anchors(feature_hw: Sequence[int], stride, sizes: Sequence[float],
                     ratios: Sequence[float]) -> np.ndarray:
    """All anchors of a feature map, ``[H * W * A, 4]`` float32 xyxy image pixels (a static NumPy array).

    Row ``(y * W + x) * A + a`` is base anchor ``a`` (see :func:`base_anchors`: ratio-major, size-minor)
    shifted by ``(stride_x * x, stride_y * y)``, as torchvision's ``AnchorGenerator`` (anchors are centred on
    the top-left pixel of their cell, not on the cell centre). The order is position-major (row-major over
    the map), then anchor index, so an RPN's 1x1-conv output ``[B, H, W, A * k]`` (channel ``a * k + j``)
    reshaped to ``[B, H * W * A, k]`` lines up row for row.

    Args:
      feature_hw: ``(H, W)`` of the feature map (static ints >= 1).
      stride: int or ``(stride_y, stride_x)`` in image pixels per feature cell.
      sizes: anchor sizes in pixels (sqrt of area), e.g. (128, 256, 512).
      ratios: aspect ratios h / w, e.g. (0.5, 1.0, 2.0).
    Raises:
      ValueError: bad feature_hw, stride, sizes or ratios.
    """
    if len(feature_hw) != 2 or any(int(v) != v or v < 1 for v in feature_hw):
        raise ValueError(f"feature_hw must be two positive ints (H, W), got {feature_hw!r}")
    if np.ndim(stride) == 0:
        stride = (stride, stride)
    if len(stride) != 2 or any(not (s > 0) for s in stride):
        raise ValueError(f"stride must be a positive number or (stride_y, stride_x), got {stride!r}")
    h, w = int(feature_hw[0]), int(feature_hw[1])
    base = base_anchors(sizes, ratios)
    sx = np.arange(w, dtype=np.float32) * np.float32(stride[1])
    sy = np.arange(h, dtype=np.float32) * np.float32(stride[0])
    shift_y, shift_x = np.meshgrid(sy, sx, indexing="ij")
    shifts = np.stack([shift_x, shift_y, shift_x, shift_y], axis=-1).reshape(-1, 1, 4)
    return (shifts + base[None, :, :]).reshape(-1, 4).astype(np.float32)


def num_anchors(sizes: Sequence[float], ratios: Sequence[float]) -> int:
    """A, the number of anchors per feature-map position."""
    return len(tuple(sizes)) * len(tuple(ratios))
