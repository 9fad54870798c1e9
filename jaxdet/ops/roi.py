"""RoI max pooling and RoIAlign on NHWC feature maps, with torchvision.ops' exact semantics.

Both take RoIs either flat (``boxes [R, 4]`` with ``box_batch_index [R]``) or per image (``boxes [N, R, 4]``
with ``box_batch_index=None``, RoIs of image n read only image n's map; output ``[N, R, ph, pw, C]``). They jit
with static shapes, vmap, and differentiate with respect to the features. Gradients with respect to the boxes
are not defined (torchvision has none either); they are stopped.

How they are computed (why it is fast on a GPU):

* ``roi_pool``: a max over a rectangle is an idempotent range query, so a 2D sparse table of the map (the max of
  ``[h, h + 2^a) x [w, w + 2^b)`` for every start and every level pair up to the map's size) answers each bin
  with 4 overlapping lookups of C-vectors, whatever the bin size. The primal (inference) path builds and reads
  value tables only; under differentiation a custom VJP also tracks each entry's first argmax (row-major, ties
  to the lower flat index) and scatters the cotangent to it, which is torchvision's gradient (autodiff of max
  would split it between ties).
* ``roi_align``: bilinear sampling is separable. With ``Wy [R, ph, H]`` and ``Wx [R, pw, W]`` holding, per
  output row / column, the bilinear weights of its ``sampling_ratio`` samples (divided by sampling_ratio; the
  per-axis "outside the map" test and clamping are per axis too, so the product is exactly torchvision's
  sample weight), ``out[r] = Wy[r] @ F[b_r] @ Wx[r]^T``. The forward pass gathers the ``4 s^2`` corners of
  every bin (one fused XLA gather, reading L2-resident rows of C), the backward pass is the transpose of the
  separable form, i.e. two matmuls and no scatter. The dense form's first matmul contracts the map's rows, so
  for flat RoIs of several images it runs over all N images' rows (a one-hot image index folded into Wy):
  N times the work of the per-image form, which is why the per-image form (or vmap over images) is the fast one.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxdet.ops.boxes import _check_boxes

POOL_METHODS = ("auto", "direct", "table2d", "rowexact", "table1d")
ALIGN_METHODS = ("auto", "gather_dense", "gather", "dense")  # (+ "gather_autodiff" inside, for benchmarks)


def _output_size(output_size) -> tuple[int, int]:
    if isinstance(output_size, int) and not isinstance(output_size, bool):
        output_size = (output_size, output_size)
    if (not isinstance(output_size, (tuple, list)) or len(output_size) != 2
            or any(not isinstance(v, int) or isinstance(v, bool) or v < 1 for v in output_size)):
        raise ValueError(f"output_size must be a positive int or (h, w) of positive ints, got {output_size!r}")
    return int(output_size[0]), int(output_size[1])


def _check_roi_inputs(features, boxes, box_batch_index):
    """Validates either form; returns True for per-image RoIs ([N, R, 4] boxes, box_batch_index None)."""
    if jnp.ndim(features) != 4:
        raise ValueError(f"features must be NHWC [N, H, W, C], got shape {tuple(jnp.shape(features))}")
    if box_batch_index is None:
        _check_boxes("boxes", boxes)
        if jnp.ndim(boxes) != 3 or jnp.shape(boxes)[0] != jnp.shape(features)[0]:
            raise ValueError(f"with box_batch_index=None, boxes must be per image [N, R, 4] with N = "
                             f"{jnp.shape(features)[0]} (features' batch), got shape {tuple(jnp.shape(boxes))}")
        return True
    _check_boxes("boxes", boxes, ndim=2)
    r = jnp.shape(boxes)[0]
    if jnp.shape(box_batch_index) != (r,):
        raise ValueError(f"box_batch_index must have shape [R] = ({r},), got {tuple(jnp.shape(box_batch_index))}")
    if not jnp.issubdtype(jnp.result_type(box_batch_index), jnp.integer):
        raise TypeError(f"box_batch_index must be integers, got dtype {jnp.result_type(box_batch_index)}")
    return False


def _flatten_per_image(boxes):
    """[N, R, 4] -> ([N * R, 4], [N * R] image index)."""
    n, r, _ = jnp.shape(boxes)
    return jnp.reshape(boxes, (n * r, 4)), jnp.repeat(jnp.arange(n, dtype=jnp.int32), r)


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


def _pool_bins(start, end, scale, pooled: int, size: int):
    """torchvision's roi_pool bin edges along one axis: ([R, pooled] lo, hi) clipped to [0, size] (int32)."""
    start = _round_half_away(start * scale).astype(jnp.int32)
    end = _round_half_away(end * scale).astype(jnp.int32)
    length_i = jnp.maximum(end - start + 1, 1)
    # Bin edges floor(p * fl(L / P)) and ceil((p + 1) * fl(L / P)) in float32 as torchvision. XLA may turn the
    # division into an approximate reciprocal multiply, which moves edges by one cell at exact multiples, so
    # for L up to a bound the edges come from a table computed here with IEEE NumPy math.
    lmax = max(4 * size, 1024)
    t_lo, t_hi = _bin_edge_table(pooled, lmax)
    bin_size = length_i.astype(jnp.float32)[:, None] / _runtime_f32(pooled)
    p = jnp.arange(pooled, dtype=jnp.float32)
    li = jnp.minimum(length_i, lmax)
    exact = (length_i <= lmax)[:, None]
    lo = jnp.where(exact, jnp.asarray(t_lo)[li], jnp.floor(p * bin_size).astype(jnp.int32)) + start[:, None]
    hi = jnp.where(exact, jnp.asarray(t_hi)[li], jnp.ceil((p + 1) * bin_size).astype(jnp.int32)) + start[:, None]
    return jnp.clip(lo, 0, size), jnp.clip(hi, 0, size)


def _level(length, levels: int):
    """floor(log2(length)) for 1 <= length < 2^levels, as int32."""
    return jnp.sum(length[..., None] >= (1 << jnp.arange(1, levels, dtype=jnp.int32)), axis=-1).astype(jnp.int32)


def _pick(va, ia, vb, ib):
    """The larger value; on ties the lower flat index (= the first in row-major order)."""
    take_b = (vb > va) | ((vb == va) & (ib < ia))
    return jnp.where(take_b, vb, va), jnp.where(take_b, ib, ia)


def _max_pair(va, ia, vb, ib):
    """Elementwise max of two tables; with argmax tables (``ia`` not None) by :func:`_pick`'s tie rule."""
    if ia is None:
        return jnp.maximum(va, vb), None
    return _pick(va, ia, vb, ib)


def _shift(x, s: int, axis: int):
    """``x`` moved ``s`` cells toward lower indices along ``axis`` (wrapping); None stays None."""
    return None if x is None else jnp.roll(x, -s, axis=axis)


def _width_levels(fs, lw: int, with_arg: bool) -> list:
    """``[(value, argmax)]`` for b < lw: the max of fs [N, H, W, C] over [w, w + 2^b) at each (h, w) (and its
    flat index h * W + w, or None without with_arg). Entries whose window leaves the map hold wrapped junk."""
    n, h, w, c = fs.shape
    arg = jnp.broadcast_to(jnp.arange(h * w, dtype=jnp.int32).reshape(1, h, w, 1), fs.shape) if with_arg else None
    row = [(fs, arg)]
    for b in range(1, lw):
        v, i = row[-1]
        s = 1 << (b - 1)
        row.append(_max_pair(v, i, _shift(v, s, 2), _shift(i, s, 2)))
    return row


def _flatten_levels(levels: list, c: int):
    """Level grid ``[[(value, argmax)]]`` -> ``[levels * N * H * W, C]`` value and argmax (or None) tables."""
    flat = [t for r_ in levels for t in r_]
    tv = jnp.stack([v for v, _ in flat]).reshape(-1, c)
    ta = None if flat[0][1] is None else jnp.stack([i for _, i in flat]).reshape(-1, c)
    return tv, ta


def _sparse_table_2d(fs, lh: int, lw: int, with_arg: bool):
    """Range-max tables of fs [N, H, W, C]: level (a, b) holds the max of [h, h + 2^a) x [w, w + 2^b) at (h, w)
    (and, with_arg, its first row-major argmax as the flat index h * W + w). Entries whose window would leave
    the map hold wrapped-around junk; queries never read them. Returns [lh * lw * N * H * W, C] arrays."""
    levels = [_width_levels(fs, lw, with_arg)]
    for a in range(1, lh):
        s = 1 << (a - 1)
        levels.append([_max_pair(v, i, _shift(v, s, 1), _shift(i, s, 1)) for v, i in levels[-1]])
    return _flatten_levels(levels, fs.shape[-1])


def _levels_for(cap: int, size: int) -> int:
    """Table levels (windows 2^0 .. 2^(levels - 1)) that answer every bin of at most ``cap`` cells with 2
    overlapping windows per axis (2 windows of 2^k cover up to 2^(k + 1) cells); never more than the full
    table for ``size`` (bit_length(size) levels, whose top window already covers any clipped bin)."""
    return max(1, min((max(cap, 1) - 1).bit_length(), size.bit_length()))


def _pool_rowexact_max(feat, hs, lenh, ws, lenw, bidx, lh: int, lw: int, with_arg: bool):
    """``method="rowexact"``: level (a, b) of the table holds the max of [h, h + a + 1) x [w, w + 2^b), i.e.
    every bin height 1..lh exactly and power-of-two widths, so a bin needs 2 lookups (left / right window)
    instead of 4, for lh instead of bit_length(lh - 1) row levels. Needs every bin height <= lh."""
    n, h, w, c = feat.shape
    row = _width_levels(feat, lw, with_arg)
    levels = [row]
    for a in range(1, lh):  # height a + 1 = height a, and the single row a below it
        levels.append([_max_pair(v, i, _shift(v0, a, 1), _shift(i0, a, 1))
                       for (v, i), (v0, i0) in zip(levels[-1], row)])
    tv, ta = _flatten_levels(levels, c)
    kw = _level(lenw, lw)
    w1 = jnp.maximum(ws + lenw - (1 << kw), 0)
    base = (((jnp.minimum(lenh, lh) - 1)[:, :, None] * lw + kw[:, None, :]) * n + bidx[:, None, None]) * (h * w)
    q = [base + (hs * w)[:, :, None] + cols[:, None, :] for cols in (ws, w1)]
    return _lookup(tv, ta, q)


def _lookup(tv, ta, q):
    """Max (and first row-major argmax) of table rows ``tv[q[k]]`` over the overlapping windows k."""
    if ta is None:
        return functools.reduce(jnp.maximum, [tv[qk] for qk in q]), None
    v, a = tv[q[0]], ta[q[0]]
    for qk in q[1:]:
        v, a = _pick(v, a, tv[qk], ta[qk])
    return v, a


def _pool_table2d_max(feat, hs, lenh, ws, lenw, bidx, lh: int, lw: int, with_arg: bool):
    """Per-bin max (and argmax) from a 2D sparse table of lh x lw levels: 4 overlapping windows per bin.
    Exact for bins of at most 2^lh rows and 2^lw columns (any bin when lh, lw are the full table's)."""
    n, h, w, c = feat.shape
    tv, ta = _sparse_table_2d(feat, lh, lw, with_arg)
    kh, kw = _level(lenh, lh), _level(lenw, lw)
    h1, w1 = jnp.maximum(hs + lenh - (1 << kh), 0), jnp.maximum(ws + lenw - (1 << kw), 0)
    base = ((kh[:, :, None] * lw + kw[:, None, :]) * n + bidx[:, None, None]) * (h * w)  # [R, ph, pw]
    # The 4 corners' windows cover the bin exactly (they overlap, which a max does not mind).
    q = [base + (rows * w)[:, :, None] + cols[:, None, :] for rows in (hs, h1) for cols in (ws, w1)]
    return _lookup(tv, ta, q)


# ------------------------------------------------------------------------------------ direct (Pallas) pool


def _pool_direct_kernel(hs_ref, lh_ref, ws_ref, lw_ref, b_ref, f_ref, o_ref, *a_ref, w: int):
    """One program per bin (grid (R, ph, pw)): the max over the bin's cells of C-vectors read from the map, rows
    then columns; a strictly greater value replaces the running max, so the first maximal cell in row-major
    order wins, as torchvision's argmax (``a_ref``: its flat index y * W + x, when asked for)."""
    from jax.experimental import pallas as pl

    r, p, q = pl.program_id(0), pl.program_id(1), pl.program_id(2)
    b, y0, ny, x0, nx = b_ref[r], hs_ref[r, p], lh_ref[r, p], ws_ref[r, q], lw_ref[r, q]
    c = f_ref.shape[-1]

    def row(i, carry):
        def col(j, carry):
            acc, arg = carry
            v = f_ref[b, y0 + i, x0 + j, :].astype(jnp.float32)
            better = v > acc
            return jnp.where(better, v, acc), jnp.where(better, (y0 + i) * w + x0 + j, arg)
        return lax.fori_loop(0, nx, col, carry)

    acc, arg = lax.fori_loop(0, ny, row, (jnp.full((c,), -jnp.inf, jnp.float32), jnp.zeros((c,), jnp.int32)))
    # an empty bin (ny or nx 0) is written as 0 here rather than masked by another pass over the output
    o_ref[r, p, q, :] = jnp.where((ny > 0) & (nx > 0), acc, 0.0).astype(o_ref.dtype)
    if a_ref:
        a_ref[0][r, p, q, :] = arg


def _pool_direct_max(feat, hs, lenh, ws, lenw, bidx, with_arg: bool, interpret: bool = False, warps: int = 4):
    """``method="direct"``: per bin the max of its cells (and, with_arg, the flat index y * W + x of the first
    maximal cell), one Pallas (Triton) program per bin reading the bin's C-vectors straight from the map (it
    stays in a GPU's L2: 2.4 MB per bfloat16 image at 38 x 64 x 512); no table is built. Bins as
    :func:`_pool_table2d_max`'s (inside the map), except that a length may be 0: that bin is empty and its
    value 0 (its index 0, unused: the backward masks empty bins). Channels are zero-padded to a power of
    two for Triton. ``interpret``: Pallas interpret mode (any backend; slow, for tests). ``warps``: Triton
    warps per program.
    Returns ``([R, ph, pw, C] in feat's dtype, int32 of the same shape or None)``."""
    from jax.experimental import pallas as pl

    n, h, w, c = feat.shape
    r, ph = hs.shape
    pw = ws.shape[1]
    cp = 1 << (c - 1).bit_length()
    if cp != c:
        feat = jnp.pad(feat, ((0, 0), (0, 0), (0, 0), (0, cp - c)))
    shape = (r, ph, pw, cp)
    outs = [jax.ShapeDtypeStruct(shape, feat.dtype)] + ([jax.ShapeDtypeStruct(shape, jnp.int32)] if with_arg
                                                        else [])
    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu
        kw["compiler_params"] = plgpu.CompilerParams(num_warps=warps, num_stages=1)
    i32 = lambda x: jnp.asarray(x, jnp.int32)  # noqa: E731
    res = pl.pallas_call(functools.partial(_pool_direct_kernel, w=w), out_shape=outs, grid=(r, ph, pw),
                         interpret=interpret, name="jaxdet_roi_pool_direct", **kw)(
        i32(hs), i32(lenh), i32(ws), i32(lenw), i32(bidx), feat)
    v = res[0][..., :c]
    return v, (res[1][..., :c] if with_arg else None)


def _roi_pool_table2d(features, boxes, bidx, ph, pw, scale, max_bin=None, structure="table2d", fallback=True,
                      warps=4):
    """max_bin: None (full table) or static (rows, cols): the capped structure answers bins up to that size;
    a call with a longer bin takes the full table instead (lax.cond; fallback=False skips that test and is
    wrong for such bins: benchmarks only)."""
    n, h, w, c = features.shape
    hs, he = _pool_bins(boxes[:, 1], boxes[:, 3], scale, ph, h)  # [R, ph]
    ws, we = _pool_bins(boxes[:, 0], boxes[:, 2], scale, pw, w)  # [R, pw]
    empty_h, empty_w = he <= hs, we <= ws
    empty = empty_h[:, :, None] | empty_w[:, None, :]  # [R, ph, pw]
    # Empty bins get a valid 1-cell query (masked afterwards) so every lookup stays inside the tables.
    hs, ws = jnp.minimum(hs, h - 1), jnp.minimum(ws, w - 1)
    lenh, lenw = jnp.maximum(he - hs, 1), jnp.maximum(we - ws, 1)
    full = (h.bit_length(), w.bit_length())  # levels 2^0 .. 2^floor(log2(size)): any bin
    if max_bin is None:
        capped, fits_h, fits_w = None, None, None
    elif structure == "rowexact":
        capped = (min(max_bin[0], h), _levels_for(max_bin[1], w))
        fits_h, fits_w = capped[0], 1 << capped[1]
    else:
        capped = (_levels_for(max_bin[0], h), _levels_for(max_bin[1], w))
        fits_h, fits_w = 1 << capped[0], 1 << capped[1]
    if capped is not None and fits_h >= h and fits_w >= w:  # the cap is no smaller than the map: no test
        fallback = False
    capped_fn = _pool_rowexact_max if structure == "rowexact" else _pool_table2d_max
    bins = (hs, lenh, ws, lenw, bidx)
    # Exactness test on the bins actually used (empty bins count as 1 cell): one scalar per call (the direct
    # kernel reads every cell of a bin, so it needs none).
    tested = capped is not None and fallback and structure != "direct"
    over = (jnp.any(lenh > fits_h) | jnp.any(lenw > fits_w)) if tested else jnp.bool_(0)
    zero = np.zeros((), features.dtype)  # a constant, not a tracer: the custom VJP rules close over it
    hw = h * w

    def table_maxes(feat, bins, over, with_arg):
        if capped is None:
            return _pool_table2d_max(feat, *bins, *full, with_arg)
        fast = lambda f, b: capped_fn(f, *b, *capped, with_arg)  # noqa: E731
        if not fallback:
            return fast(feat, bins)
        # Bins longer than the cap would need more windows than the capped table offers: such a call runs
        # the full table (exact for every bin) instead of returning a wrong max.
        return lax.cond(over, lambda f, b: _pool_table2d_max(f, *b, *full, with_arg), fast, feat, bins)

    # the kernel's bins: an empty one has length 0 (it writes the 0 itself)
    kbins = (hs, jnp.where(empty_h, 0, lenh), ws, jnp.where(empty_w, 0, lenw), bidx)

    def maxes(feat, bins, kbins, empty, over, with_arg):
        """Per-bin maxima with empty bins 0 (and the argmax, with_arg)."""
        def table(f, b, e):
            v, a = table_maxes(f, b, over, with_arg)
            return jnp.where(e[..., None], zero, v), a

        if structure not in ("auto", "direct"):
            return table(feat, bins, empty)
        # The kernel where the computation runs on an NVIDIA GPU (chosen at lowering time); elsewhere "auto"
        # takes the table and "direct" the same kernel in Pallas interpret mode.
        cuda = lambda f, b, kb, e: _pool_direct_max(f, *kb, with_arg, warps=warps)  # noqa: E731
        interpreted = lambda f, b, kb, e: _pool_direct_max(f, *kb, with_arg, interpret=True)  # noqa: E731
        other = interpreted if structure == "direct" else (lambda f, b, kb, e: table(f, b, e))
        return lax.platform_dependent(feat, bins, kbins, empty, cuda=cuda, default=other)

    @jax.custom_vjp
    def pool(feat, bins, kbins, empty, over):
        return maxes(feat, bins, kbins, empty, over, False)[0]

    def pool_fwd(feat, bins, kbins, empty, over):
        v, a = maxes(feat, bins, kbins, empty, over, True)
        flat = (bins[4][:, None, None, None] * hw + a) * c + jnp.arange(c, dtype=jnp.int32)  # [R, ph, pw, C]
        return v, (flat, empty)

    def pool_bwd(res, g):
        flat, empty = res
        g = jnp.where(empty[..., None], 0.0, g.astype(jnp.float32))
        df = jnp.zeros((n * hw * c,), jnp.float32).at[flat.reshape(-1)].add(g.reshape(-1))
        return df.reshape(n, h, w, c).astype(features.dtype), None, None, None, None

    pool.defvjp(pool_fwd, pool_bwd)
    return pool(features, bins, kbins, empty, over)


def _roi_pool_table1d(features, boxes, bidx, ph, pw, scale):
    """A simpler form (a range-max table along W, then a masked max over all H rows per bin,
    gradient by autodiff of the argmax gather): O(R * ph * pw * H * C). Kept for benchmarks."""
    n, h, w, c = features.shape
    r = boxes.shape[0]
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
    cells = jnp.arange(h)

    def argmax_one(box, b):
        hs, he = _pool_bins(box[None, 1], box[None, 3], scale, ph, h)
        ws, we = _pool_bins(box[None, 0], box[None, 2], scale, pw, w)
        hs, he, ws, we = hs[0], he[0], ws[0], we[0]
        rows = (cells[None, :] >= hs[:, None]) & (cells[None, :] < he[:, None])  # [ph, H]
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
        empty = (he <= hs)[:, None] | (we <= ws)[None, :]
        return best_h, best_w, empty

    chunk = max(1, min(r, 128))
    best_h, best_w, empty = lax.map(lambda a: argmax_one(*a), (boxes, bidx), batch_size=chunk)
    ci = jnp.arange(c)
    vals = features[bidx[:, None, None, None], best_h, best_w, ci[None, None, None, :]]
    return jnp.where(empty[..., None], jnp.zeros((), features.dtype), vals)


def roi_pool_max_bin(extent_hw, output_size) -> tuple[int, int]:
    """The longest roi_pool bin, in cells (rows, cols), of any RoI whose scaled and rounded corners lie in
    ``[0, extent_h] x [0, extent_w]`` cells: the ``max_bin`` to pass to :func:`roi_pool` for such RoIs.

    A RoI of at most ``L = extent + 1`` cells gets bins of ``ceil((p + 1) * L / P) - floor(p * L / P)``
    cells (at most ``ceil(L / P) + 1``; computed here with torchvision's float32 edges); clipping to the map
    only shrinks them. For RoIs clipped to an image of ``(H_img, W_img)`` pixels pass
    ``extent_hw = (H_img * spatial_scale, W_img * spatial_scale)`` rounded up, e.g. the map's size + 1 when
    the map is the floor of the image over the stride.

    Args:
      extent_hw: (h, w) non-negative numbers, in feature cells.
      output_size: int or (ph, pw).
    Returns:
      (max rows, max cols) of a bin, ints >= 1.
    """
    ph, pw = _output_size(output_size)
    if (not isinstance(extent_hw, (tuple, list)) or len(extent_hw) != 2
            or any(not np.isfinite(v) or v < 0 for v in extent_hw)):
        raise ValueError(f"extent_hw must be (h, w) of finite numbers >= 0, got {extent_hw!r}")

    def one(extent, pooled):
        lmax = int(np.floor(float(extent) + 0.5)) + 1  # round(corner) <= round(extent): length <= that + 1
        lo, hi = _bin_edge_table(pooled, lmax)
        return max(1, int((hi - lo)[1:].max()))

    return one(extent_hw[0], ph), one(extent_hw[1], pw)


def roi_pool(features, boxes, box_batch_index, output_size, spatial_scale: float = 1.0, *,
             method: str = "auto", max_bin=None):
    """Max-pool each RoI into an ``output_size`` grid, as ``torchvision.ops.roi_pool``.

    Box corners are scaled by ``spatial_scale`` and rounded half away from zero; the RoI spans
    ``round(x1)..round(x2)`` inclusive (at least one cell); bin ``p`` covers
    ``[floor(p * bin), ceil((p + 1) * bin))`` cells from the RoI start, clipped to the map; empty bins give 0.
    The gradient flows to the first maximal cell of each bin in row-major order (torchvision's argmax).
    Bin edges are exact (float32 as torchvision) for RoIs up to max(4 * size, 1024) cells long; longer ones
    may move an edge by one cell where the float32 product is an exact integer.

    Methods (the same values and gradients; speed in BENCHMARKS.md):
      "auto" (default): "direct" where the computation runs on an NVIDIA GPU (chosen at lowering time),
        "table2d" elsewhere.
      "direct": one Pallas (Triton) program per bin that reads the bin's cells from the map (L2-resident) and
        keeps the running max and its first argmax; no table. On other backends the same kernel runs in
        Pallas interpret mode (slow; for tests). ``max_bin`` is not needed (any bin is exact). On an H100
        (8 x 1000 RoIs, 38 x 64 x 512 bf16 maps) 0.73 ms forward / 2.24 ms forward + backward against the
        capped table's 1.96 / 11.2 and torchvision's 2.65 / 4.97.
      "table2d", "rowexact", "table1d": below (the CPU's choice).

    Cost (``method="table2d"``): range-max tables of ``bit_length(H) * bit_length(W)`` map-sized levels (e.g.
    36 x the map at 38 x 63), then 4 C-vector lookups per bin; under differentiation an int32 argmax table of
    the same size too, and the backward pass is a scatter-add of ``R * ph * pw * C`` values (as torchvision's
    atomicAdd). ``method="table1d"`` is a simpler O(R * ph * pw * H * C) form, kept for benchmarks.

    ``max_bin=(rows, cols)`` (static; an int means both) caps the table at the levels that bins of at most
    that size need: ``bit_length(rows - 1) x bit_length(cols - 1)`` levels (3 x 4 for (7, 11), the bound of
    RoIs inside a 38 x 64 map at 7 x 7: see :func:`roi_pool_max_bin`) instead of 6 x 7. The result is the
    same for any RoIs: the call tests (one scalar on the device) whether some bin is longer than the capped
    table covers (2^levels cells per axis, i.e. up to 8 x 16 for (7, 11)) and then takes the full table for
    the whole call (``lax.cond``; under ``vmap`` XLA evaluates both branches, so vmapped calls pay for
    both). The cap is a speed promise, never a change of the answer.
    ``method="rowexact"`` (needs ``max_bin``) stores every bin height 1..rows exactly and power-of-two widths
    (``rows x bit_length(cols - 1)`` levels, 7 x 4 for (7, 11)) and reads 2 windows per bin instead of 4;
    longer bins fall back to the full table as above.

    Args:
      features: ``[N, H, W, C]`` float, finite.
      boxes: ``[R, 4]`` float xyxy in input-image pixels, or ``[N, R, 4]`` per image with
        ``box_batch_index=None``.
      box_batch_index: ``[R]`` int, the image of each RoI (out-of-range values are clamped), or None.
      output_size: int or ``(ph, pw)`` static.
      spatial_scale: feature cells per image pixel, e.g. 1/16.
      method: "auto" (default), "direct", "table2d", "rowexact" or "table1d".
      max_bin: None (full table), a static int >= 1 or (rows, cols) of ints >= 1 (the table methods, and
        "auto" where it takes the table).
    Returns:
      ``[R, ph, pw, C]`` (``[N, R, ph, pw, C]`` per image) in the dtype of features.
    Raises:
      ValueError / TypeError: wrong ranks or shapes, non-integer box_batch_index, bad output_size, method or
      max_bin.
    """
    return _roi_pool(features, boxes, box_batch_index, output_size, spatial_scale, method=method, max_bin=max_bin)


def _check_max_bin(max_bin):
    if max_bin is None:
        return None
    if isinstance(max_bin, int) and not isinstance(max_bin, bool):
        max_bin = (max_bin, max_bin)
    if (not isinstance(max_bin, (tuple, list)) or len(max_bin) != 2
            or any(not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1 for v in max_bin)):
        raise ValueError(f"max_bin must be None, a static int >= 1 or (rows, cols) of ints >= 1, got {max_bin!r}")
    return int(max_bin[0]), int(max_bin[1])


def _roi_pool(features, boxes, box_batch_index, output_size, spatial_scale=1.0, *, method="auto",
              max_bin=None, fallback=True, warps=4):
    """roi_pool with the benchmark-only knobs ``fallback=False`` (no exactness test: wrong for longer bins)
    and ``warps`` (Triton warps per program of the direct kernel)."""
    per_image = _check_roi_inputs(features, boxes, box_batch_index)
    ph, pw = _output_size(output_size)
    if method not in POOL_METHODS:
        raise ValueError(f"method must be one of {POOL_METHODS}, got {method!r}")
    max_bin = _check_max_bin(max_bin)
    if method == "rowexact" and max_bin is None:
        raise ValueError("method='rowexact' needs max_bin (it stores every bin height up to max_bin[0])")
    features = jnp.asarray(features)
    n, h, w, c = features.shape
    if per_image:
        nr = jnp.shape(boxes)[1]
        out = _roi_pool(features, *_flatten_per_image(boxes), (ph, pw), spatial_scale, method=method,
                        max_bin=max_bin, fallback=fallback, warps=warps)
        return out.reshape(n, nr, ph, pw, c)
    if jnp.shape(boxes)[0] == 0:
        return jnp.zeros((0, ph, pw, c), features.dtype)
    boxes = lax.stop_gradient(jnp.asarray(boxes, jnp.float32))
    bidx = jnp.clip(jnp.asarray(box_batch_index, jnp.int32), 0, n - 1)
    scale = jnp.asarray(spatial_scale, jnp.float32)
    if method == "table1d":
        return _roi_pool_table1d(features, boxes, bidx, ph, pw, scale)
    return _roi_pool_table2d(features, boxes, bidx, ph, pw, scale, max_bin, method, fallback, warps)


# ------------------------------------------------------------------------------------------------ RoIAlign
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


def _dense_weights(low, high, wlow, whigh, pooled: int, grid: int, size: int):
    """[R, pooled * grid] corner indices / weights -> [R, pooled, size] float32: the weight of map row (or
    column) i in output row p, averaged over the grid samples (the 1 / grid of the 1 / grid^2 mean)."""
    cells = jnp.arange(size, dtype=jnp.int32)
    m = ((cells == low[..., None]) * wlow[..., None] + (cells == high[..., None]) * whigh[..., None])
    return m.reshape(low.shape[0], pooled, grid, size).sum(axis=2) / float(grid)


def _compute_dtype(dtype):
    return dtype if dtype in (jnp.bfloat16, jnp.float16) else jnp.float32


def _align_dense(features, bidx, wy, wx, order: str = "auto", precision=None):
    """out[r] = Wy[r] @ F[b_r] @ Wx[r]^T as two matmuls (float32 accumulation). features [N, H, W, C],
    wy [R, ph, H], wx [R, pw, W] float32 -> [R, ph, pw, C] float32. order "h" contracts rows first (any N;
    N > 1 folds a one-hot image index into Wy: N times the work); "w" contracts columns first (N = 1 only);
    "auto": for N = 1 the order whose intermediate ([R, pw, H, C] or [R, ph, W, C]) is smaller, else "h"."""
    n, h, w, c = features.shape
    r, ph, _ = wy.shape
    pw = wx.shape[1]
    if order == "auto":
        order = "w" if n == 1 and pw * h < ph * w else "h"
    cdt = _compute_dtype(features.dtype)
    if precision is None:  # float32 maps keep float32 products (no TF32); 16-bit maps multiply natively
        precision = lax.Precision.HIGHEST if cdt == jnp.float32 else lax.Precision.DEFAULT
    f = features.astype(cdt)
    dot = functools.partial(lax.dot_general, precision=precision, preferred_element_type=jnp.float32)
    if order == "w":
        if n != 1:
            raise ValueError("order='w' needs a single image")
        ft = f[0].transpose(1, 0, 2).reshape(w, h * c)
        t = dot(wx.reshape(r * pw, w).astype(cdt), ft, (((1,), (0,)), ((), ()))).astype(cdt)
        t = t.reshape(r, pw, h, c)
        wyb = jnp.broadcast_to(wy[:, None], (r, pw, ph, h)).astype(cdt)
        out = dot(wyb, t, (((3,), (2,)), ((0, 1), (0, 1))))  # [R, pw, ph, C]
        return out.transpose(0, 2, 1, 3)
    if n == 1:
        wy1, f2 = wy.reshape(r * ph, h), f.reshape(h, w * c)
    else:
        onehot = (bidx[:, None] == jnp.arange(n, dtype=jnp.int32)).astype(jnp.float32)  # [R, N]
        wy1 = (onehot[:, None, :, None] * wy[:, :, None, :]).reshape(r * ph, n * h)
        f2 = f.reshape(n * h, w * c)
    t = dot(wy1.astype(cdt), f2, (((1,), (0,)), ((), ()))).astype(cdt).reshape(r, ph, w, c)
    wxb = jnp.broadcast_to(wx[:, None], (r, ph, pw, w)).astype(cdt)
    return dot(wxb, t, (((3,), (2,)), ((0, 1), (0, 1))))  # [R, ph, pw, C]


def _align_gather(features, bidx, yl, yh, wyl, wyh, xl, xh, wxl, wxh, g: int):
    """The 4 g^2 bilinear corners of every bin in one gather of C-rows, weighted and summed in float32."""
    n, h, w, c = features.shape
    r = bidx.shape[0]
    ph, pw = yl.shape[1] // g, xl.shape[1] // g
    ys = jnp.stack([yl, yh], -1).reshape(r, ph, 1, g, 2, 1, 1)
    wys = jnp.stack([wyl, wyh], -1).reshape(r, ph, 1, g, 2, 1, 1)
    xs = jnp.stack([xl, xh], -1).reshape(r, 1, pw, 1, 1, g, 2)
    wxs = jnp.stack([wxl, wxh], -1).reshape(r, 1, pw, 1, 1, g, 2)
    k = 4 * g * g
    idx = (bidx.reshape(r, 1, 1, 1, 1, 1, 1) * (h * w) + ys * w + xs).reshape(r, ph, pw, k)
    wt = (wys * wxs).reshape(r, ph, pw, k) / float(g * g)
    vals = features.reshape(n * h * w, c)[idx].astype(jnp.float32)  # [R, ph, pw, k, C]
    # A multiply-and-sum, not an einsum: XLA fuses the gather into the reduction, where a dot_general could
    # become a batched matmul over a materialised [R, ph, pw, k, C] float32 gather.
    return jnp.sum(vals * wt[..., None], axis=3)


def _align_gather_old(features, bidx, yl, yh, wyl, wyh, xl, xh, wxl, wxh, g: int):
    """A simpler form, kept for benchmarks: 4 corner gathers of [R, ph * g, pw * g, C], summed, then the g x g mean."""
    r, c = bidx.shape[0], features.shape[3]
    ph, pw = yl.shape[1] // g, xl.shape[1] // g
    b = bidx[:, None, None]

    def corner(yi, xi, wy, wx):
        v = features[b, yi[:, :, None], xi[:, None, :]].astype(jnp.float32)  # [R, ph*g, pw*g, C]
        return v * (wy[:, :, None] * wx[:, None, :])[..., None]

    acc = corner(yl, xl, wyl, wxl) + corner(yl, xh, wyl, wxh) + corner(yh, xl, wyh, wxl) + corner(yh, xh, wyh, wxh)
    return acc.reshape(r, ph, g, pw, g, c).sum(axis=(2, 4)) / float(g * g)


def _roi_align_flat(features, boxes, bidx, ph, pw, scale, g, aligned, method, order="auto", precision=None,
                    gather="fused"):
    """Flat RoIs; features [N, H, W, C], boxes [R, 4] float32 (gradient stopped), bidx [R] int32 in range."""
    n, h, w, c = features.shape
    offset = 0.5 if aligned else 0.0
    scaled = boxes * scale - offset
    x1, y1, x2, y2 = scaled[:, 0], scaled[:, 1], scaled[:, 2], scaled[:, 3]
    rw, rh = x2 - x1, y2 - y1
    if not aligned:
        rw, rh = jnp.maximum(rw, 1.0), jnp.maximum(rh, 1.0)
    sample = jax.vmap(_axis_samples, in_axes=(0, 0, None, None, None))
    ys = sample(y1, rh / _runtime_f32(ph), ph, g, h)  # 4 x [R, ph * g]: low, high, weight low, weight high
    xs = sample(x1, rw / _runtime_f32(pw), pw, g, w)
    gather_fn = _align_gather if gather == "fused" else _align_gather_old
    if method == "gather_autodiff":  # benchmarks only: the scatter-add autodiff derives, in the map's dtype
        return gather_fn(features, bidx, *ys, *xs, g)
    if method == "gather":
        @jax.custom_vjp
        def align_g(feat, bidx, ys, xs):
            return gather_fn(feat, bidx, *ys, *xs, g)

        def align_g_fwd(feat, bidx, ys, xs):
            return align_g(feat, bidx, ys, xs), (bidx, ys, xs)

        def align_g_bwd(res, ct):
            # The transpose of the gather, accumulated in float32: autodiff would scatter-add in the map's
            # dtype, which for bfloat16 is slow (no native atomics; 390 ms for 8000 RoIs on an H200) and loses
            # the gradient's low bits.
            bidx, ys, xs = res
            fshape = jax.ShapeDtypeStruct(features.shape, jnp.float32)
            (df,) = jax.linear_transpose(lambda f: _align_gather(f, bidx, *ys, *xs, g), fshape)(
                ct.astype(jnp.float32))
            return df.astype(features.dtype), None, None, None

        align_g.defvjp(align_g_fwd, align_g_bwd)
        return align_g(features, bidx, ys, xs)
    wy = _dense_weights(*ys, ph, g, h)
    wx = _dense_weights(*xs, pw, g, w)
    dense = functools.partial(_align_dense, order=order, precision=precision)
    if method == "dense":
        return dense(features, bidx, wy, wx)

    @jax.custom_vjp
    def align(feat, bidx, ys, xs, wy, wx):
        return gather_fn(feat, bidx, *ys, *xs, g)

    def align_fwd(feat, bidx, ys, xs, wy, wx):
        return align(feat, bidx, ys, xs, wy, wx), (bidx, wy, wx)

    def align_bwd(res, ct):
        bidx, wy, wx = res
        # The op is linear in the features: its VJP is the transpose of the separable (matmul) form.
        fshape = jax.ShapeDtypeStruct(features.shape, features.dtype)
        (df,) = jax.linear_transpose(lambda f: dense(f, bidx, wy, wx), fshape)(ct.astype(jnp.float32))
        return df, None, None, None, None, None

    align.defvjp(align_fwd, align_bwd)
    return align(features, bidx, ys, xs, wy, wx)


def roi_align(features, boxes, box_batch_index, output_size, spatial_scale: float = 1.0,
              sampling_ratio: int = 2, aligned: bool = False, *, method: str = "auto"):
    """RoIAlign (He et al. 2017) as ``torchvision.ops.roi_align`` with a fixed ``sampling_ratio``.

    Box corners are scaled by ``spatial_scale`` (and shifted by -0.5 when ``aligned``, the half-pixel
    correction); without ``aligned`` the RoI is at least 1 x 1 cell. Each bin averages
    ``sampling_ratio ** 2`` bilinear samples placed at ``start + p * bin + (i + 0.5) * bin / sampling_ratio``;
    samples with y < -1, y > H, x < -1 or x > W contribute 0, others are clamped into the map as torchvision.
    torchvision's adaptive default (sampling_ratio <= 0, ceil(roi / bin) samples) needs data-dependent shapes
    and is not offered.

    Methods (all the same function up to float32 rounding; see the module docstring):
      "gather_dense": forward by one gather of the 4 s^2 corners per bin, backward by the separable matmuls.
      "gather": the same forward, backward by a float32 scatter-add of every corner (torchvision's way).
      "dense": forward and backward by the separable matmuls (float32 maps at full float32 precision).
      "auto" (default): "gather_dense" for per-image RoIs or a single image, "gather" for flat RoIs of N > 1
      images (whose matmuls would run over all N maps' rows: N times the per-image work).
    Pass RoIs per image (``[N, R, 4]``, ``box_batch_index=None``) where you can: on an H200 (issue 2's
    workload, float32) its forward+backward took 2.4-3.0 ms against 6.8 ms for torchvision (BENCHMARKS.md).

    Args:
      features: ``[N, H, W, C]`` float.
      boxes: ``[R, 4]`` float xyxy in input-image pixels, or ``[N, R, 4]`` per image with
        ``box_batch_index=None``.
      box_batch_index: ``[R]`` int, the image of each RoI (out-of-range values are clamped), or None.
      output_size: int or ``(ph, pw)`` static.
      spatial_scale: feature cells per image pixel, e.g. 1/16.
      sampling_ratio: static int > 0, samples per bin along each axis.
      aligned: static bool.
      method: see above.
    Returns:
      ``[R, ph, pw, C]`` (``[N, R, ph, pw, C]`` per image) in the dtype of features, accumulated in float32
      (the dense form rounds one intermediate to the map's dtype for 16-bit maps).
    Raises:
      ValueError / TypeError: wrong ranks or shapes, non-integer box_batch_index, bad output_size,
      sampling_ratio or method.
    """
    per_image = _check_roi_inputs(features, boxes, box_batch_index)
    ph, pw = _output_size(output_size)
    if not isinstance(sampling_ratio, int) or isinstance(sampling_ratio, bool) or sampling_ratio < 1:
        raise ValueError(f"sampling_ratio must be a static int > 0 (adaptive sampling is not jit-able), "
                         f"got {sampling_ratio!r}")
    if method not in ALIGN_METHODS:
        raise ValueError(f"method must be one of {ALIGN_METHODS}, got {method!r}")
    features = jnp.asarray(features)
    n, h, w, c = features.shape
    if method == "auto":
        method = "gather_dense" if per_image or n == 1 else "gather"
    if per_image:
        r = jnp.shape(boxes)[1]
        if r == 0:
            return jnp.zeros((n, 0, ph, pw, c), features.dtype)
        boxes = lax.stop_gradient(jnp.asarray(boxes, jnp.float32))
        one = lambda f, b: _roi_align_flat(f[None], b, jnp.zeros((r,), jnp.int32), ph, pw,  # noqa: E731
                                           jnp.asarray(spatial_scale, jnp.float32), sampling_ratio, aligned,
                                           method)
        return jax.vmap(one)(features, boxes).astype(features.dtype)
    if jnp.shape(boxes)[0] == 0:
        return jnp.zeros((0, ph, pw, c), features.dtype)
    boxes = lax.stop_gradient(jnp.asarray(boxes, jnp.float32))
    bidx = jnp.clip(jnp.asarray(box_batch_index, jnp.int32), 0, n - 1)
    out = _roi_align_flat(features, boxes, bidx, ph, pw, jnp.asarray(spatial_scale, jnp.float32), sampling_ratio,
                          aligned, method)
    return out.astype(features.dtype)
