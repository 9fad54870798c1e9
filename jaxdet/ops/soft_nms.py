"""Soft-NMS (Bodla et al. 2017; the seed's eq. (8)): ``max_output`` sequential selections, two ways.

Each step picks the best live score (argmax, O(N)), computes that box's IoU against all N boxes (O(N); no
N x N matrix), rescales the other scores and drops those that fell below ``score_threshold``.

* ``impl="loop"``: one XLA while loop that exits as soon as no live score remains; ``unroll`` steps share one
  loop iteration to amortise the per-iteration cost of a device-side loop (guarded steps are no-ops). Each
  step is a handful of XLA kernels, so on a GPU the loop costs about 10 us a selection whatever N is.
* ``impl="pallas"``: one Pallas (Triton) program per image that keeps the image's N scores and boxes in
  registers and runs all ``max_output`` steps inside the kernel (a step is two block reductions and a few
  vector ops), so a batch of images is one kernel launch. Under ``vmap`` the mapped axis becomes the kernel's
  grid. Off a GPU it runs in Pallas interpret mode (slow; tests).
* ``impl="auto"`` (default): the kernel where the computation runs on an NVIDIA GPU (chosen at lowering time)
  and N fits (:data:`PALLAS_MAX_N`), the loop elsewhere.

Both give the same selections (ties to the lower index) and the same rescored values up to float32 rounding
of the IoU (Triton may contract a multiply-add that XLA keeps apart).
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax import lax

from jaxdet.ops.boxes import _iou_pairs, fit_iou_range
from jaxdet.ops.nms import _check_inputs, _valid_mask

_METHODS = ("linear", "gaussian")
_IMPLS = ("auto", "loop", "pallas")
# Boxes per image held by one program (in registers); larger N takes the loop. Measured on a GPU at N = 2000
# (the detector's pre_nms_detections); past a few thousand the vectors spill out of registers.
PALLAS_MAX_N = 4096


def _check_sigma(method, sigma) -> None:
    """Gaussian soft-NMS divides by ``sigma``: a concrete sigma <= 0 (or NaN) raises ValueError here. A traced
    sigma cannot be checked inside jit; the detector's comes from ``ModelConfig.soft_nms_sigma``, checked when
    the config is built."""
    if method != "gaussian":
        return
    try:
        value = float(sigma)
    except (TypeError, jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return  # traced
    if not value > 0 or not math.isfinite(value):
        raise ValueError(f"gaussian soft-NMS needs a finite sigma > 0, got {sigma!r}")


def _soft_nms_impl(boxes, scores, classes, valid, method, iou_threshold, sigma, score_threshold, max_output,
                   unroll, impl="auto", warps=4):
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    if not isinstance(unroll, int) or unroll < 1:
        raise ValueError(f"unroll must be a static int >= 1, got {unroll!r}")
    if impl not in _IMPLS:
        raise ValueError(f"impl must be one of {_IMPLS}, got {impl!r}")
    if not isinstance(warps, int) or isinstance(warps, bool) or warps < 1:
        raise ValueError(f"warps must be a static int >= 1, got {warps!r}")
    _check_sigma(method, sigma)
    n = jnp.shape(boxes)[0]
    if n == 0 or max_output == 0:
        return (jnp.full((max_output,), -1, jnp.int32), jnp.zeros((max_output,), jnp.float32),
                jnp.zeros((), jnp.int32))
    (b,) = fit_iou_range(jnp.asarray(boxes, jnp.float32))  # huge coordinates: IoU without overflow
    s0 = jnp.asarray(scores, jnp.float32)
    thr = jnp.asarray(score_threshold, jnp.float32)
    # Dead boxes carry -inf; NaN fails every comparison, so it is dead from the start.
    s0 = jnp.where(_valid_mask(s0, valid) & (s0 >= thr), s0, -jnp.inf)
    cls = None if classes is None else jnp.asarray(classes)
    if impl == "loop" or (impl == "auto" and n > PALLAS_MAX_N):
        return _soft_nms_loop(b, s0, cls, iou_threshold, sigma, thr, method=method, max_output=max_output,
                              unroll=unroll)
    c = jnp.zeros((n,), jnp.int32) if cls is None else cls.astype(jnp.int32)
    params = jnp.stack([jnp.asarray(x, jnp.float32) for x in (iou_threshold, sigma, thr)])
    idx, out_s = _pallas_fn(method, int(max_output), cls is not None, impl == "auto", unroll, warps)(b, s0, c,
                                                                                                     params)
    return idx, out_s, jnp.sum(idx >= 0).astype(jnp.int32)


def _soft_nms_loop(b, s0, cls, iou_threshold, sigma, thr, *, method, max_output, unroll):
    """impl="loop": (indices [max_output], scores [max_output], count) from masked scores s0 (-inf = dead)."""
    n = b.shape[0]
    neg_inf = jnp.float32(-jnp.inf)
    idx = lax.iota(jnp.int32, n)

    def pick(s):
        i = jnp.argmax(s).astype(jnp.int32)
        return i, s[i] > neg_inf

    def step(c):
        k, s, out_i, out_s, i, live = c
        active = live & (k < max_output)
        out_i = out_i.at[k].set(jnp.where(active, i, -1), mode="drop")
        out_s = out_s.at[k].set(jnp.where(active, s[i], 0.0), mode="drop")
        iou = _iou_pairs(b[i][None, :], b)
        if method == "linear":
            wgt = jnp.where(iou >= iou_threshold, 1.0 - iou, 1.0)
        else:
            wgt = jnp.exp(-(iou * iou) / sigma)
        if cls is not None:
            wgt = jnp.where(cls == cls[i], wgt, 1.0)
        new = s * wgt
        new = jnp.where((new >= thr) & (idx != i), new, neg_inf)
        s = jnp.where(active, new, s)
        i, live = pick(s)
        return k + active.astype(jnp.int32), s, out_i, out_s, i, live

    def body(c):
        for _ in range(unroll):
            c = step(c)
        return c

    def cond(c):
        return c[5] & (c[0] < max_output)

    i0, live0 = pick(s0)
    init = (jnp.zeros((), jnp.int32), s0, jnp.full((max_output,), -1, jnp.int32),
            jnp.zeros((max_output,), jnp.float32), i0, live0)
    k, _, out_i, out_s, _, _ = lax.while_loop(cond, body, init)
    return out_i, out_s, k


def _soft_nms_kernel(p_ref, x1_ref, y1_ref, x2_ref, y2_ref, s_ref, c_ref, oi_ref, os_ref, *, method, max_output,
                     use_cls):
    """One program per image (grid (B,)): all ``max_output`` selections of soft-NMS over the image's row of
    ``s_ref [B, Np]`` (dead = -inf), the same steps as :func:`_soft_nms_loop`; a dead row leaves -1 / 0."""
    from jax.experimental import pallas as pl

    r = pl.program_id(0)
    n, d = s_ref.shape[-1], oi_ref.shape[-1]
    t, sigma, thr = p_ref[r, 0], p_ref[r, 1], p_ref[r, 2]
    x1, y1, x2, y2 = x1_ref[r, :], y1_ref[r, :], x2_ref[r, :], y2_ref[r, :]
    cls = c_ref[r, :]
    area = jnp.maximum(x2 - x1, 0.0) * jnp.maximum(y2 - y1, 0.0)
    idx = lax.broadcasted_iota(jnp.int32, (n,), 0)
    slot = lax.broadcasted_iota(jnp.int32, (d,), 0)
    neg_inf = jnp.float32(-jnp.inf)

    def step(k, carry):
        s, out_i, out_s = carry
        m = jnp.max(s)
        live = m > neg_inf
        # argmax with ties to the lower index, as jnp.argmax
        i = jnp.minimum(jnp.min(jnp.where(s == m, idx, n)), n - 1)
        a1, b1, a2, b2 = x1_ref[r, i], y1_ref[r, i], x2_ref[r, i], y2_ref[r, i]
        # _iou_pairs(box i, all boxes), operation for operation
        area_i = jnp.maximum(a2 - a1, 0.0) * jnp.maximum(b2 - b1, 0.0)
        iw = jnp.maximum(jnp.minimum(a2, x2) - jnp.maximum(a1, x1), 0.0)
        ih = jnp.maximum(jnp.minimum(b2, y2) - jnp.maximum(b1, y1), 0.0)
        inter = iw * ih
        union = area_i + area - inter
        iou = jnp.where(union > 0, inter / jnp.where(union > 0, union, 1.0), 0.0)
        if method == "linear":
            wgt = jnp.where(iou >= t, 1.0 - iou, 1.0)
        else:
            wgt = jnp.exp(-(iou * iou) / sigma)
        if use_cls:
            wgt = jnp.where(cls == c_ref[r, i], wgt, 1.0)
        new = s * wgt
        new = jnp.where((new >= thr) & (idx != i), new, neg_inf)
        put = (slot == k) & live
        return jnp.where(live, new, s), jnp.where(put, i, out_i), jnp.where(put, m, out_s)

    init = (s_ref[r, :], jnp.full((d,), -1, jnp.int32), jnp.zeros((d,), jnp.float32))
    _, out_i, out_s = lax.fori_loop(0, max_output, step, init)
    oi_ref[r, :] = out_i
    os_ref[r, :] = out_s


def _soft_nms_pallas(b, s0, c, params, *, method, max_output, use_cls, interpret=False, warps=4):
    """The kernel on a batch: b [B,N,4], s0 [B,N] (dead = -inf), c [B,N] int32, params [B,3] (T, sigma,
    threshold) -> (indices [B,max_output] int32, scores [B,max_output] float32). N and max_output are padded
    to powers of two (>= 16) for Triton: padded boxes are dead."""
    from jax.experimental import pallas as pl

    bsz, n = s0.shape
    npad = max(16, 1 << (n - 1).bit_length())
    d = max(16, 1 << (max_output - 1).bit_length())
    pad = ((0, 0), (0, npad - n))
    coords = [jnp.pad(b[..., j], pad) for j in range(4)]
    s0 = jnp.pad(s0, pad, constant_values=-jnp.inf)
    c = jnp.pad(c, pad, constant_values=-1)
    p = jnp.pad(params.astype(jnp.float32), ((0, 0), (0, 1)))
    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu
        kw["compiler_params"] = plgpu.CompilerParams(num_warps=warps, num_stages=1)
    out_i, out_s = pl.pallas_call(
        functools.partial(_soft_nms_kernel, method=method, max_output=max_output, use_cls=use_cls),
        out_shape=[jax.ShapeDtypeStruct((bsz, d), jnp.int32), jax.ShapeDtypeStruct((bsz, d), jnp.float32)],
        grid=(bsz,), interpret=interpret, name="jaxdet_soft_nms", **kw)(p, *coords, s0, c)
    return out_i[:, :max_output], out_s[:, :max_output]


@functools.lru_cache(maxsize=None)
def _pallas_fn(method: str, max_output: int, use_cls: bool, auto: bool, unroll: int, warps: int = 4):
    """Single-image entry ``f(b [N,4], s0 [N], c [N] int32, params [3]) -> (indices, scores)``: the kernel with
    B = 1 on CUDA; elsewhere the loop (``auto``) or the kernel in interpret mode. Under ``vmap`` the mapped
    axis becomes the kernel's batch (one launch for all images)."""
    kern = functools.partial(_soft_nms_pallas, method=method, max_output=max_output, use_cls=use_cls, warps=warps)

    def loop_one(b, s0, c, p):
        i, s, _ = _soft_nms_loop(b, s0, c if use_cls else None, p[0], p[1], p[2], method=method,
                                 max_output=max_output, unroll=unroll)
        return i, s

    other = jax.vmap(loop_one) if auto else functools.partial(kern, interpret=True)

    def batched(b, s0, c, p):
        return lax.platform_dependent(b, s0, c, p, cuda=kern, default=other)

    @jax.custom_batching.custom_vmap
    def one(b, s0, c, p):
        i, s = batched(b[None], s0[None], c[None], p[None])
        return i[0], s[0]

    @one.def_vmap
    def _rule(axis_size, in_batched, b, s0, c, p):
        b, s0, c, p = (x if bt else jnp.broadcast_to(x, (axis_size,) + x.shape)
                       for x, bt in zip((b, s0, c, p), in_batched))
        return batched(b, s0, c, p), (True, True)

    return one


def soft_nms(boxes, scores, *, method: str = "linear", iou_threshold=0.3, sigma=0.5, score_threshold=0.001,
             max_output: int, valid=None, unroll: int = 8, impl: str = "auto", warps: int = 4):
    """Soft-NMS: decay the scores of boxes overlapping each selected box instead of dropping them.

    Repeatedly select the live box M with the highest current score, then rescale every other live box i:
    ``linear`` (seed eq. (8)): ``s_i * (1 - IoU(M, i))`` if ``IoU >= iou_threshold`` (inclusive, as eq. (8):
    a box at exactly IoU == iou_threshold is rescaled; hard :func:`jaxdet.ops.nms` is strict, IoU > T), else
    unchanged;
    ``gaussian`` (Bodla et al. 2017): ``s_i * exp(-IoU(M, i)^2 / sigma)``. A box whose score is (or falls)
    below ``score_threshold`` is dropped. NaN scores and ``valid == False`` boxes are never selected and never
    rescale others. Equal scores select the lower index first. Scores are expected non-negative (e.g.
    probabilities): the weights are in [0, 1], so no score ever rises.

    Args:
      boxes: ``[N, 4]`` float xyxy pixels; scores: ``[N]`` float.
      method: static "linear" or "gaussian".
      iou_threshold: T for linear (may be traced). sigma: gaussian width (may be traced).
      score_threshold: drop level (may be traced).
      max_output: static int, number of selections.
      valid: optional ``[N]`` bool mask for padded inputs.
      unroll: static selections per loop iteration of ``impl="loop"`` (a speed knob; results do not depend on
        it; 8 was fastest on an H100, see BENCHMARKS.md).
      impl: static "auto" (the Pallas kernel on an NVIDIA GPU for N <= PALLAS_MAX_N, else the loop), "loop"
        or "pallas" (the kernel; Pallas interpret mode off a GPU). See the module docstring.
      warps: static Triton warps per program of the kernel (4; a speed knob).
    Returns:
      ``(indices int32[max_output], scores float32[max_output], num_valid int32[])`` in selection order,
      each with its rescored score at selection; padded with -1 and 0.
    Raises:
      ValueError: wrong shapes or ranks, bad max_output, method, unroll, impl or warps; a concrete gaussian
        sigma that is not a finite number > 0.
    """
    _check_inputs(boxes, scores, max_output, valid)
    return _soft_nms_impl(boxes, scores, None, valid, method, iou_threshold, sigma, score_threshold,
                          max_output, unroll, impl, warps)


def batched_soft_nms(boxes, scores, classes, *, method: str = "linear", iou_threshold=0.3, sigma=0.5,
                     score_threshold=0.001, max_output: int, valid=None, unroll: int = 8, impl: str = "auto",
                     warps: int = 4):
    """Class-aware :func:`soft_nms`: a selected box rescales only boxes of its own class.

    Selections over all classes still come in descending current-score order, so this equals running
    soft-NMS per class and merging the selections by score at selection (ties aside).

    Args:
      classes: ``[N]`` int class ids; everything else as :func:`soft_nms`.
    Returns:
      ``(indices int32[max_output], scores float32[max_output], num_valid int32[])``.
    Raises:
      ValueError: wrong shapes or ranks, bad max_output, method, unroll, impl or warps; a concrete gaussian
        sigma that is not a finite number > 0.
    """
    _check_inputs(boxes, scores, max_output, valid, classes)
    return _soft_nms_impl(boxes, scores, classes, valid, method, iou_threshold, sigma, score_threshold,
                          max_output, unroll, impl, warps)
