"""Box geometry and the Faster R-CNN box coding (seed eq. (6)), numerically equal to torchvision.

Boxes are ``[..., 4]`` float xyxy in pixels with no "+1" convention: a box ``(x1, y1, x2, y2)`` has width
``x2 - x1`` and height ``y2 - y1``.

Range: IoU (``box_iou``, and the NMS functions through :func:`fit_iou_range`) holds for any finite
coordinates whose differences are finite (float32: ``|x| < 1.7e38``). Areas of boxes past about ``1e18``
would overflow float32 (a 1e19-wide box's area is inf, inf / inf is NaN), so such inputs are first scaled by a
power of two, which changes no IoU (exact in floating point); below that range nothing is scaled and the
results are bitwise those of the plain formula.
"""
from __future__ import annotations

import math
from typing import Sequence

import jax.numpy as jnp

# torchvision.models.detection._utils.BoxCoder's default bbox_xform_clip: keeps exp(dw) finite.
BBOX_XFORM_CLIP = math.log(1000.0 / 16)


def _check_boxes(name: str, boxes, ndim: int | None = None) -> None:
    shape = jnp.shape(boxes)
    if len(shape) < 1 or shape[-1] != 4:
        raise ValueError(f"{name} must have shape [..., 4] (xyxy), got shape {tuple(shape)}")
    if ndim is not None and len(shape) != ndim:
        raise ValueError(f"{name} must have rank {ndim} ([N, 4]), got shape {tuple(shape)}")


def _check_weights(weights) -> tuple[float, float, float, float]:
    w = tuple(float(v) for v in weights)
    if len(w) != 4:
        raise ValueError(f"weights must be 4 numbers (wx, wy, ww, wh), got {weights!r}")
    return w


def fit_iou_range(*arrays):
    """``arrays`` (``[..., 4]`` xyxy boxes, one dtype) scaled together by one power of two so that no area, sum
    of two areas or intersection overflows: scale 1 (the arrays unchanged) when every finite coordinate is
    below ``2**t`` with ``8 * 4**t`` under the dtype's maximum (float32: ``t = 61``, about 2.3e18), else
    ``2**(t - e)`` for the largest coordinate ``< 2**e``. IoU is scale invariant and a power-of-two scaling is
    exact, so IoUs stay bitwise the same (barring underflow of boxes 2**60 times smaller than the largest).
    Jit-able; returns a tuple."""
    dt = jnp.result_type(*arrays)
    if not jnp.issubdtype(dt, jnp.floating):
        return arrays
    t = int(math.floor(math.log2(math.sqrt(float(jnp.finfo(dt).max) / 8)))) - 1
    big = jnp.zeros((), dt)
    for a in arrays:
        a = jnp.asarray(a, dt)
        if a.size:
            big = jnp.maximum(big, jnp.max(jnp.where(jnp.isfinite(a), jnp.abs(a), 0)))
    e = jnp.frexp(big)[1]
    scale = jnp.ldexp(jnp.ones((), dt), jnp.minimum(0, t - e))
    return tuple(jnp.asarray(a, dt) * scale for a in arrays)


def box_area(boxes):
    """Area of xyxy boxes.

    Args:
      boxes: ``[..., 4]`` float xyxy pixels.
    Returns:
      ``[...]`` float, ``max(x2 - x1, 0) * max(y2 - y1, 0)``. Inverted boxes have area 0 (torchvision would
      return the signed product there; everywhere else the values are identical).
    Raises:
      ValueError: last axis is not 4.
    """
    _check_boxes("boxes", boxes)
    boxes = jnp.asarray(boxes)
    w = jnp.maximum(boxes[..., 2] - boxes[..., 0], 0)
    h = jnp.maximum(boxes[..., 3] - boxes[..., 1], 0)
    return w * h


def box_iou(a, b):
    """Pairwise intersection over union.

    Args:
      a: ``[N, 4]`` float xyxy pixels.
      b: ``[M, 4]`` float xyxy pixels.
    Returns:
      ``[N, M]`` float IoU in [0, 1]. Pairs with zero union (both boxes empty) get 0 instead of
      torchvision's NaN, so degenerate boxes never suppress anything. Coordinates past 1e18 are fine
      (:func:`fit_iou_range`); they must be finite.
    Raises:
      ValueError: a or b is not ``[N, 4]``.
    """
    _check_boxes("a", a, ndim=2)
    _check_boxes("b", b, ndim=2)
    a, b = fit_iou_range(jnp.asarray(a), jnp.asarray(b))
    return _iou_pairs(a[:, None, :], b[None, :, :])


def _iou_pairs(a, b):
    """IoU of broadcastable ``[..., 4]`` box arrays (no checks; used in the NMS inner loops)."""
    area_a = jnp.maximum(a[..., 2] - a[..., 0], 0) * jnp.maximum(a[..., 3] - a[..., 1], 0)
    area_b = jnp.maximum(b[..., 2] - b[..., 0], 0) * jnp.maximum(b[..., 3] - b[..., 1], 0)
    iw = jnp.maximum(jnp.minimum(a[..., 2], b[..., 2]) - jnp.maximum(a[..., 0], b[..., 0]), 0)
    ih = jnp.maximum(jnp.minimum(a[..., 3], b[..., 3]) - jnp.maximum(a[..., 1], b[..., 1]), 0)
    inter = iw * ih
    union = area_a + area_b - inter
    return jnp.where(union > 0, inter / jnp.where(union > 0, union, 1), 0)


def clip_boxes(boxes, image_hw):
    """Clip boxes to the image ``[0, w] x [0, h]`` (torchvision's ``clip_boxes_to_image``).

    Args:
      boxes: ``[..., 4]`` float xyxy pixels.
      image_hw: ``(h, w)`` pixels, a pair or a ``[2]`` array (may be traced; vmap it for per-image sizes).
    Returns:
      boxes of the same shape and dtype.
    Raises:
      ValueError: boxes' last axis is not 4 or image_hw is not a pair.
    """
    _check_boxes("boxes", boxes)
    boxes = jnp.asarray(boxes)
    if isinstance(image_hw, (tuple, list)):
        if len(image_hw) != 2:
            raise ValueError(f"image_hw must be (h, w), got {len(image_hw)} values")
        hw = jnp.stack([jnp.asarray(v, dtype=boxes.dtype) for v in image_hw])
    else:
        hw = jnp.asarray(image_hw, dtype=boxes.dtype)
    if hw.shape != (2,):
        raise ValueError(f"image_hw must be (h, w), got shape {hw.shape}")
    h, w = hw[0], hw[1]
    x = jnp.clip(boxes[..., 0::2], 0, w)
    y = jnp.clip(boxes[..., 1::2], 0, h)
    return jnp.stack([x[..., 0], y[..., 0], x[..., 1], y[..., 1]], axis=-1)


def encode_boxes(reference, proposals, weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0)):
    """Regression targets of ``reference`` (ground truth) relative to ``proposals`` (anchors), seed eq. (6).

    ``t = (wx (x - xa) / wa, wy (y - ya) / ha, ww log(w / wa), wh log(h / ha))`` on centres ``(x, y)`` and sizes,
    exactly torchvision's ``BoxCoder.encode_single``.

    Args:
      reference: ``[..., 4]`` float xyxy pixels (targets).
      proposals: ``[..., 4]`` float xyxy pixels, broadcastable with reference; positive width and height.
      weights: static ``(wx, wy, ww, wh)``, e.g. (1, 1, 1, 1) for the RPN, (10, 10, 5, 5) for the box head.
    Returns:
      ``[..., 4]`` deltas (broadcast shape).
    Raises:
      ValueError: last axis not 4 or weights not 4 numbers.
    """
    _check_boxes("reference", reference)
    _check_boxes("proposals", proposals)
    wx, wy, ww, wh = _check_weights(weights)
    reference = jnp.asarray(reference)
    proposals = jnp.asarray(proposals)
    ex_w = proposals[..., 2] - proposals[..., 0]
    ex_h = proposals[..., 3] - proposals[..., 1]
    ex_cx = proposals[..., 0] + 0.5 * ex_w
    ex_cy = proposals[..., 1] + 0.5 * ex_h
    gt_w = reference[..., 2] - reference[..., 0]
    gt_h = reference[..., 3] - reference[..., 1]
    gt_cx = reference[..., 0] + 0.5 * gt_w
    gt_cy = reference[..., 1] + 0.5 * gt_h
    dx = wx * (gt_cx - ex_cx) / ex_w
    dy = wy * (gt_cy - ex_cy) / ex_h
    dw = ww * jnp.log(gt_w / ex_w)
    dh = wh * jnp.log(gt_h / ex_h)
    return jnp.stack([dx, dy, dw, dh], axis=-1)


def decode_boxes(deltas, proposals, weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0)):
    """Inverse of :func:`encode_boxes`, torchvision's ``BoxCoder.decode_single``.

    ``dw`` and ``dh`` (after dividing by their weights) are clamped from above at ``log(1000 / 16)``.

    Args:
      deltas: ``[..., 4]`` float ``(dx, dy, dw, dh)``.
      proposals: ``[..., 4]`` float xyxy pixels, broadcastable with deltas (e.g. ``[R, 1, 4]`` against
        per-class deltas ``[R, K, 4]``).
      weights: static ``(wx, wy, ww, wh)``.
    Returns:
      ``[..., 4]`` xyxy pixels in the dtype of deltas (not clipped; see :func:`clip_boxes`).
    Raises:
      ValueError: last axis not 4 or weights not 4 numbers.
    """
    _check_boxes("deltas", deltas)
    _check_boxes("proposals", proposals)
    wx, wy, ww, wh = _check_weights(weights)
    deltas = jnp.asarray(deltas)
    proposals = jnp.asarray(proposals, dtype=deltas.dtype)
    widths = proposals[..., 2] - proposals[..., 0]
    heights = proposals[..., 3] - proposals[..., 1]
    ctr_x = proposals[..., 0] + 0.5 * widths
    ctr_y = proposals[..., 1] + 0.5 * heights
    dx = deltas[..., 0] / wx
    dy = deltas[..., 1] / wy
    dw = jnp.minimum(deltas[..., 2] / ww, BBOX_XFORM_CLIP)
    dh = jnp.minimum(deltas[..., 3] / wh, BBOX_XFORM_CLIP)
    pred_cx = dx * widths + ctr_x
    pred_cy = dy * heights + ctr_y
    half_w = 0.5 * (jnp.exp(dw) * widths)
    half_h = 0.5 * (jnp.exp(dh) * heights)
    return jnp.stack([pred_cx - half_w, pred_cy - half_h, pred_cx + half_w, pred_cy + half_h], axis=-1)
