"""Soft-NMS (Bodla et al. 2017; the seed's eq. (8)) as one on-device while loop.

Each step picks the best live score (argmax, O(N)), computes that box's IoU against all N boxes (O(N); no
N x N matrix), rescales the other scores and drops those that fell below ``score_threshold``. The loop runs
at most ``max_output`` steps and exits as soon as no live score remains. ``unroll`` steps share one loop
iteration to amortise the per-iteration cost of a device-side while loop (guarded steps are no-ops).
"""
from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from jaxdet.ops.boxes import _iou_pairs
from jaxdet.ops.nms import _check_inputs, _valid_mask

_METHODS = ("linear", "gaussian")


def _soft_nms_impl(boxes, scores, classes, valid, method, iou_threshold, sigma, score_threshold, max_output,
                   unroll):
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    if not isinstance(unroll, int) or unroll < 1:
        raise ValueError(f"unroll must be a static int >= 1, got {unroll!r}")
    n = jnp.shape(boxes)[0]
    if n == 0 or max_output == 0:
        return (jnp.full((max_output,), -1, jnp.int32), jnp.zeros((max_output,), jnp.float32),
                jnp.zeros((), jnp.int32))
    b = jnp.asarray(boxes, jnp.float32)
    s0 = jnp.asarray(scores, jnp.float32)
    thr = jnp.asarray(score_threshold, jnp.float32)
    neg_inf = jnp.float32(-jnp.inf)
    # Dead boxes carry -inf; NaN fails every comparison, so it is dead from the start.
    s0 = jnp.where(_valid_mask(s0, valid) & (s0 >= thr), s0, neg_inf)
    cls = None if classes is None else jnp.asarray(classes)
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


def soft_nms(boxes, scores, *, method: str = "linear", iou_threshold=0.3, sigma=0.5, score_threshold=0.001,
             max_output: int, valid=None, unroll: int = 8):
    """Soft-NMS: decay the scores of boxes overlapping each selected box instead of dropping them.

    Repeatedly select the live box M with the highest current score, then rescale every other live box i:
    ``linear`` (seed eq. (8)): ``s_i * (1 - IoU(M, i))`` if ``IoU >= iou_threshold``, else unchanged;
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
      unroll: static selections per loop iteration (a speed knob; results do not depend on it; 8 was
        fastest on an H100, see BENCHMARKS.md).
    Returns:
      ``(indices int32[max_output], scores float32[max_output], num_valid int32[])`` in selection order,
      each with its rescored score at selection; padded with -1 and 0.
    Raises:
      ValueError: wrong shapes or ranks, bad max_output, method or unroll.
    """
    _check_inputs(boxes, scores, max_output, valid)
    return _soft_nms_impl(boxes, scores, None, valid, method, iou_threshold, sigma, score_threshold,
                          max_output, unroll)


def batched_soft_nms(boxes, scores, classes, *, method: str = "linear", iou_threshold=0.3, sigma=0.5,
                     score_threshold=0.001, max_output: int, valid=None, unroll: int = 8):
    """Class-aware :func:`soft_nms`: a selected box rescales only boxes of its own class.

    Selections over all classes still come in descending current-score order, so this equals running
    soft-NMS per class and merging the selections by score at selection (ties aside).

    Args:
      classes: ``[N]`` int class ids; everything else as :func:`soft_nms`.
    Returns:
      ``(indices int32[max_output], scores float32[max_output], num_valid int32[])``.
    Raises:
      ValueError: wrong shapes or ranks, bad max_output, method or unroll.
    """
    _check_inputs(boxes, scores, max_output, valid, classes)
    return _soft_nms_impl(boxes, scores, classes, valid, method, iou_threshold, sigma, score_threshold,
                          max_output, unroll)
