"""RoI max pooling and RoIAlign on NHWC feature maps, with torchvision.ops' exact semantics.

Both are gathers vmapped over RoIs, so they jit with static shapes and differentiate with respect to the
features (the backward pass is the scatter-add that autodiff derives from the gathers, as torchvision's
atomicAdd kernels). Gradients with respect to the boxes are not defined (torchvision has none either); they
are stopped.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxdet.ops.boxes import _check_boxes


def _output_size(output_size) -> tuple[int, int]:
    if isinstance(output_size, int) and not isinstance(output_size, bool):
        output_size = (output_size, output_size)
    if (not isinstance(output_size, (tuple, list)) or len(output_size) != 2
            or any(not isinstance(v, int) or isinstance(v, bool) or v < 1 for v in output_size)):
        raise ValueError(f"output_size must be a positive int or (h, w) of positive ints, got {output_size!r}")
    return int(output_size[0]), int(output_size[1])


def _check_roi_inputs(features, boxes, box_batch_index):
    if jnp.ndim(features) != 4:
        raise ValueError(f"features must be NHWC [N, H, W, C], got shape {tuple(jnp.shape(features))}")
    _check_boxes("boxes", boxes, ndim=2)
    r = jnp.shape(boxes)[0]
    if jnp.shape(box_batch_index) != (r,):
        raise ValueError(f"box_batch_index must have shape [R] = ({r},), got {tuple(jnp.shape(box_batch_index))}")
    if not jnp.issubdtype(jnp.result_type(box_batch_index), jnp.integer):
        raise TypeError(f"box_batch_index must be integers, got dtype {jnp.result_type(box_batch_index)}")


def _runtime_f32(v):
    """A float32 constant XLA cannot fold: x / c would become x * (1 / c), which is off by an ulp and moves
    floor/ceil bin edges at exact multiples (e.g. ceil(7 * (3 / 7)) = 4). torchvision divides exactly."""
    return lax.optimization_barrier(jnp.asarray(v, jnp.float32))


@functools.lru_cache(maxsize=64)
def _bin_edge_table(pooled: int, lmax: int):
    """torchvision's float32 roi_pool bin edges for RoI lengths 0..lmax: ([lmax + 1, pooled] lo, hi) int32."""
    length = np.arange(lmax + 1, dtype=np.float32)
    bin_size = (length / np.float32(pooled)).astype(np.float32)
    p = np.arange(pooled, dtype=np.float32)
    lo = np.floor((p[None, :] * bin_size[:, None]).astype(np.float32)).astype(np.int32)
    hi = np.ceil(((p[None, :] + np.float32(1)) * bin_size[:, None]).astype(np.float32)).astype(np.int32)
    return lo, hi


def _round_half_away(x):
    """C's round(): halves go away from zero (jnp.round goes to even)."""
    return jnp.sign(x) * jnp.floor(jnp.abs(x) + 0.5)


def roi_pool(features, boxes, box_batch_index, output_size, spatial_scale: float = 1.0):
    """Max-pool each RoI into an ``output_size`` grid, as ``torchvision.ops.roi_pool``.

    Box corners are scaled by ``spatial_scale`` and rounded half away from zero; the RoI spans
    ``round(x1)..round(x2)`` inclusive (at least one cell); bin ``p`` covers
    ``[floor(p * bin), ceil((p + 1) * bin))`` cells from the RoI start, clipped to the map; empty bins give 0.
    The gradient flows to the first maximal cell of each bin in row-major order (torchvision's argmax).
    Bin edges are exact (float32 as torchvision) for RoIs up to max(4 * size, 1024) cells long; longer ones
    may move an edge by one cell where the float32 product is an exact integer.
    Cost: a range-max table of the map (O(N * H * W * C * log W)), then O(R * ph * pw * H * C).

    Args:
      features: ``[N, H, W, C]`` float, finite.
      boxes: ``[R, 4]`` float xyxy in input-image pixels.
      box_batch_index: ``[R]`` int, the image of each RoI (out-of-range values are clamped).
      output_size: int or ``(ph, pw)`` static.
      spatial_scale: feature cells per image pixel, e.g. 1/16.
    Returns:
      ``[R, ph, pw, C]`` in the dtype of features.
    Raises:
      ValueError / TypeError: wrong ranks or shapes, non-integer box_batch_index, bad output_size.
    """
    _check_roi_inputs(features, boxes, box_batch_index)
    ph, pw = _output_size(output_size)
    features = jnp.asarray(features)
    n, h, w, c = features.shape
    r = jnp.shape(boxes)[0]
    if r == 0:
        return jnp.zeros((0, ph, pw, c), features.dtype)
    boxes = lax.stop_gradient(jnp.asarray(boxes, jnp.float32))
    bidx = jnp.clip(jnp.asarray(box_batch_index, jnp.int32), 0, n - 1)
    scale = jnp.asarray(spatial_scale, jnp.float32)

    def bins(start, end, pooled, size, masks=True):
        start = _round_half_away(start * scale).astype(jnp.int32)
        end = _round_half_away(end * scale).astype(jnp.int32)
        length_i = jnp.maximum(end - start + 1, 1)
        # Bin edges floor(p * fl(L / P)) and ceil((p + 1) * fl(L / P)) in float32 as torchvision. XLA may
        # turn the division into an approximate reciprocal multiply, which moves edges by one cell at exact
        # multiples, so for L up to a bound the edges come from a table computed here with IEEE NumPy math.
        lmax = max(4 * size, 1024)
        t_lo, t_hi = _bin_edge_table(pooled, lmax)
        bin_size = length_i.astype(jnp.float32) / _runtime_f32(pooled)
        p = jnp.arange(pooled, dtype=jnp.float32)
        li = jnp.minimum(length_i, lmax)
        lo = jnp.where(length_i <= lmax, jnp.asarray(t_lo)[li], jnp.floor(p * bin_size).astype(jnp.int32)) + start
        hi = jnp.where(length_i <= lmax, jnp.asarray(t_hi)[li], jnp.ceil((p + 1) * bin_size).astype(jnp.int32))
        hi = hi + start
        lo = jnp.clip(lo, 0, size)
        hi = jnp.clip(hi, 0, size)
        if not masks:
            return (lo, hi), hi <= lo
        cells = jnp.arange(size)
        return (cells[None, :] >= lo[:, None]) & (cells[None, :] < hi[:, None]), hi <= lo

    # Range-max table along W (sparse table): level k holds, for every start w, the max of [w, w + 2^k) and
    # its first argmax, so any column range is two overlapping lookups; ties prefer the left lookup, which
    # keeps the row-major first maximum. Rows are then a masked max over H. Cost per RoI: O(ph * pw * H * C)
    # instead of O(ph * H * W * C).
    levels = max(1, w).bit_length() - 1
    fs = lax.stop_gradient(features)
    neg = jnp.array(-jnp.inf, fs.dtype)
    tv = [fs]
    ta = [jnp.broadcast_to(jnp.arange(w, dtype=jnp.int32)[None, None, :, None], fs.shape)]
    for k in range(1, levels + 1):
        step = 1 << (k - 1)
        rv = jnp.concatenate([tv[-1][:, :, step:], jnp.full((n, h, step, c), neg, fs.dtype)], axis=2)
        ra = jnp.concatenate([ta[-1][:, :, step:], jnp.zeros((n, h, step, c), jnp.int32)], axis=2)
        right = rv > tv[-1]
        tv.append(jnp.where(right, rv, tv[-1]))
        ta.append(jnp.where(right, ra, ta[-1]))
    tv = jnp.stack(tv)  # [L + 1, N, H, W, C]
    ta = jnp.stack(ta)

    def argmax_one(box, b):
        rows, empty_r = bins(box[1], box[3], ph, h)  # [ph, H]
        (ws, we), empty_c = bins(box[0], box[2], pw, w, masks=False)  # [pw]
        length = jnp.maximum(we - ws, 1)
        k = jnp.sum(length[:, None] >= (1 << jnp.arange(levels + 1))[None, :], axis=1) - 1
        right_start = jnp.maximum(we - (1 << k), 0)
        hh = jnp.arange(h)[:, None]
        lv, la = tv[k[None, :], b, hh, ws[None, :]], ta[k[None, :], b, hh, ws[None, :]]  # [H, pw, C]
        rv, ra = tv[k[None, :], b, hh, right_start[None, :]], ta[k[None, :], b, hh, right_start[None, :]]
        right = rv > lv
        row_max = jnp.where(right, rv, lv)
        best_w = jnp.where(right, ra, la)
        masked = jnp.where(rows[:, :, None, None], row_max[None], neg)  # [ph, H, pw, C]
        best_h = jnp.argmax(masked, axis=1)  # [ph, pw, C]: first row holding the maximum
        best_w = jnp.take_along_axis(best_w[None], best_h[:, None], axis=1)[:, 0]  # [ph, pw, C]
        empty = empty_r[:, None] | empty_c[None, :]
        return best_h, best_w, empty

    chunk = max(1, min(r, 128))
    best_h, best_w, empty = lax.map(lambda a: argmax_one(*a), (boxes, bidx), batch_size=chunk)
    ci = jnp.arange(c)
    vals = features[bidx[:, None, None, None], best_h, best_w, ci[None, None, None, :]]
    return jnp.where(empty[..., None], jnp.zeros((), features.dtype), vals)


def _axis_samples(start, bin_size, pooled: int, grid: int, size: int):
    """torchvision's sample coordinates along one axis and their bilinear corner indices and weights."""
    k = jnp.arange(pooled * grid)
    p = (k // grid).astype(jnp.float32)
    i = (k % grid).astype(jnp.float32)
    coord = start + p * bin_size + (i + 0.5) * bin_size / _runtime_f32(grid)
    inside = (coord >= -1.0) & (coord <= size)
    coord = jnp.maximum(coord, 0.0)
    low = jnp.floor(coord).astype(jnp.int32)
    edge = low >= size - 1
    low = jnp.where(edge, size - 1, low)
    high = jnp.where(edge, size - 1, low + 1)
    coord = jnp.where(edge, low.astype(jnp.float32), coord)
    frac = coord - low
    z = inside.astype(jnp.float32)
    return low, high, (1.0 - frac) * z, frac * z


def roi_align(features, boxes, box_batch_index, output_size, spatial_scale: float = 1.0,
              sampling_ratio: int = 2, aligned: bool = False):
    """RoIAlign (He et al. 2017) as ``torchvision.ops.roi_align`` with a fixed ``sampling_ratio``.

    Box corners are scaled by ``spatial_scale`` (and shifted by -0.5 when ``aligned``, the half-pixel
    correction); without ``aligned`` the RoI is at least 1 x 1 cell. Each bin averages
    ``sampling_ratio ** 2`` bilinear samples placed at ``start + p * bin + (i + 0.5) * bin / sampling_ratio``;
    samples with y < -1, y > H, x < -1 or x > W contribute 0, others are clamped into the map as torchvision.
    torchvision's adaptive default (sampling_ratio <= 0, ceil(roi / bin) samples) needs data-dependent shapes
    and is not offered.

    Args:
      features: ``[N, H, W, C]`` float.
      boxes: ``[R, 4]`` float xyxy in input-image pixels.
      box_batch_index: ``[R]`` int, the image of each RoI (out-of-range values are clamped).
      output_size: int or ``(ph, pw)`` static.
      spatial_scale: feature cells per image pixel, e.g. 1/16.
      sampling_ratio: static int > 0, samples per bin along each axis.
      aligned: static bool.
    Returns:
      ``[R, ph, pw, C]`` in the dtype of features (accumulated in float32).
    Raises:
      ValueError / TypeError: wrong ranks or shapes, non-integer box_batch_index, bad output_size or
      sampling_ratio.
    """
    _check_roi_inputs(features, boxes, box_batch_index)
    ph, pw = _output_size(output_size)
    if not isinstance(sampling_ratio, int) or isinstance(sampling_ratio, bool) or sampling_ratio < 1:
        raise ValueError(f"sampling_ratio must be a static int > 0 (adaptive sampling is not jit-able), "
                         f"got {sampling_ratio!r}")
    features = jnp.asarray(features)
    n, h, w, c = features.shape
    r = jnp.shape(boxes)[0]
    if r == 0:
        return jnp.zeros((0, ph, pw, c), features.dtype)
    g = sampling_ratio
    boxes = lax.stop_gradient(jnp.asarray(boxes, jnp.float32))
    bidx = jnp.clip(jnp.asarray(box_batch_index, jnp.int32), 0, n - 1)
    offset = 0.5 if aligned else 0.0
    scaled = boxes * jnp.asarray(spatial_scale, jnp.float32) - offset
    x1, y1, x2, y2 = scaled[:, 0], scaled[:, 1], scaled[:, 2], scaled[:, 3]
    rw, rh = x2 - x1, y2 - y1
    if not aligned:
        rw, rh = jnp.maximum(rw, 1.0), jnp.maximum(rh, 1.0)
    sample = jax.vmap(_axis_samples, in_axes=(0, 0, None, None, None))
    yl, yh, wyl, wyh = sample(y1, rh / _runtime_f32(ph), ph, g, h)  # [R, ph * g]
    xl, xh, wxl, wxh = sample(x1, rw / _runtime_f32(pw), pw, g, w)  # [R, pw * g]

    b = bidx[:, None, None]

    def corner(yi, xi, wy, wx):
        v = features[b, yi[:, :, None], xi[:, None, :]].astype(jnp.float32)  # [R, ph*g, pw*g, C]
        return v * (wy[:, :, None] * wx[:, None, :])[..., None]

    acc = corner(yl, xl, wyl, wxl) + corner(yl, xh, wyl, wxh) + corner(yh, xl, wyh, wxl) + corner(yh, xh, wyh, wxh)
    out = acc.reshape(r, ph, g, pw, g, c).sum(axis=(2, 4)) / float(g * g)
    return out.astype(features.dtype)
