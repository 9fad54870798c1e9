"""Hard non-maximum suppression (torchvision semantics) as static-shape, jit- and vmap-able JAX.

Algorithm: build the suppression matrix ``S[j, i] = (j ranks above i) & IoU(j, i) > T`` once (one fused
O(N^2) kernel, bit-packed 32 suppressors per word: 4.5 MB at N = 6000), then iterate
``keep <- valid & ~any_j(S[j, :] & keep[j])`` from ``keep = valid`` to its fixed point. The greedy answer is
the unique fixed point (entry i depends only on boxes ranking above it), and after n sweeps the n top-ranked
entries are final, so the loop is exact; it stops as soon as a sweep changes nothing, which takes the length
of the longest "suppressed-by-a-box-that-is-itself-suppressed" chain rather than N sweeps: 6-9 on the RPN-like
proposals of bench_ops at 2000-6000 boxes, 13-15 per 1024-box block for an untrained RPN's 12000, and up to 70
once the RPN has trained a few steps (its proposals pile up on the objects; experiments/detector/nms_sweeps.py).

* ``method="auto"`` (default): ``"blocked"`` when ``max_output <= N / 2`` (the RPN's 12000 -> 2000 and
  6000 -> 1000), otherwise ``"fixpoint_unrolled"`` where the computation runs on an NVIDIA GPU and
  ``"fixpoint"`` elsewhere (``jax.lax.platform_dependent``). H100 (BENCHMARKS.md), ms at
  2000 / 6000 boxes, one image: fixpoint_unrolled 0.337 / 0.633, fixpoint 0.460 / 0.705, rank 0.546 / 0.942,
  torchvision 0.460 / 1.126; 8 images under vmap: 0.623 / 1.79, 0.783 / 1.96, 0.660 / 2.52 (torchvision,
  8 calls: 3.54 / 9.00). On this project's 2-core CPU fixpoint_unrolled took 37 / 684 ms against fixpoint's
  37 / 322 (the extra sweeps are real work there).
* ``method="fixpoint"``: sort by score, one sweep per loop iteration over the bit-packed matrix, ``nonzero``
  compaction; the fastest on the CPU, also under ``vmap`` over 8 images (what the RPN does).
* ``method="rank"``: no sort at all: "j ranks above i" (higher score, ties to the lower index) is a
  comparison inside the matrix kernel, 8 sweeps run per loop iteration, and each kept box's output slot is
  the count of kept boxes ranking above it (one fused N x N reduction), written by one scatter. Written to
  cut the fixed per-call cost on a GPU; the sort it avoids turned out cheap there (slower than
  fixpoint_unrolled in every row above), and on CPU its N^2 rank comparisons cost more.
* ``method="fixpoint_unrolled"``: sort by score first (triangular matrix), 8 sweeps per iteration (a GPU loop
  iteration costs a condition round trip, a sweep over the packed matrix little), ``nonzero`` compaction.
* ``method="fixpoint_bool"``: ``fixpoint`` with an unpacked bool matrix.
* ``method="blocked"``: boxes sorted, then taken ``block`` (1024) at a time: each block is tested against the
  compact list of boxes kept so far (at most max_output) and resolved inside by the fixed point of its own
  ``block x block`` matrix; the loop ends when max_output boxes are kept. No N x N matrix, and the work
  stops early: 8 images x 12000 boxes -> 2000 on an H200 took 2.32 ms for the RPN's whole proposal stage
  against 4.07 with fixpoint_unrolled (blocks of 512 / 2048 / 4096: 2.63 / 2.37 / 3.33). With max_output = N
  it does about as much as fixpoint (2-core CPU, 6000 boxes: 122 vs 123 ms; 2000 boxes: 26 vs 19). On an
  NVIDIA GPU it runs without host round trips (a GPU while loop of unknown trip count reads its condition back
  every iteration): one window per block, a fixed number of sweeps each, each window keeping the lanes those
  sweeps settled; only windows left over after that (a block whose suppression chain was longer) run in a
  while loop, with more sweeps each (see :func:`_blocked_nms`). Exact either way.
* ``method="greedy"``: the textbook loop: up to max_output steps, each taking the best live box and computing
  its IoU against all N (O(N) memory, O(N * max_output) work), faster when max_output is small.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from jaxdet.ops.boxes import _check_boxes, _iou_pairs, fit_iou_range

_METHODS = ("auto", "rank", "fixpoint_unrolled", "fixpoint", "fixpoint_bool", "greedy", "blocked")
# Sweeps per device-loop iteration of the "rank" / "fixpoint_unrolled" methods: RPN-like proposals converge in
# 6-7 sweeps at 2000 boxes and 8-9 at 6000 (bench_ops' boxes), so one or two loop iterations instead of 7-10,
# each of which costs a loop-condition round trip on a GPU; an extra sweep over a packed 2000 x 2000 matrix
# reads 0.5 MB.
SWEEPS_PER_ITER = 8
# Defaults of nms's ``block``, ``fast_sweeps`` and ``remainder_sweeps`` (the "blocked" method; the detector's
# ModelConfig.impl.nms_block / nms_fast_sweeps / nms_remainder_sweeps).
# block: boxes per block; each block's in-block matrix is block x block bools (1 MB), and its test against the
# kept list is max_output x block IoUs computed and reduced in one fusion.
# fast_sweeps: sweeps per window in the GPU pass (see _blocked_nms): a window is settled at once when its
# longest suppression chain is shorter than this, else only up to the first lane its last sweep changed (the
# rest goes to the next window, which costs one more window and one host read-back). experiments/detector/nms_sweeps.py
# replays the benchmark's train step: its RPN (vgg16_c4c5_2fc, 608 x 1024, 12000 -> 2000, 2 images, CPU,
# float32) needed 8-16 sweeps in its first block over 20 SGD steps (16 once) and 2-11 in the others; with 8 its
# windowed pass needed no window beyond one per block. On an H200 (BENCHMARKS.md), 8 against 16: inference
# 10.67 vs 10.79 ms, train step 24.60 vs 24.87 ms.
# remainder_sweeps: sweeps per window of the GPU pass's remainder loop (the windows after a window stopped
# short): such a window met a suppression chain longer than fast_sweeps, so the windows after it get more
# sweeps each (fewer windows, each costing a host read-back, its IoUs and its sweeps). Exact whatever the
# value. The chains grow as the RPN learns: on an H100 (bench_detector's bf16 batch-8 train step) blocks needed
# 13-15 sweeps at step 0 and up to 70 by step 16. Over the first 60 train steps (bench_detector
# --plan=train-drift, H100) the step took 37.3 ms on average with 8 remainder sweeps (54.6 ms at worst), 28.6
# ms with 64 (30.2 at worst), 30.1 with 128, 30.3 with 32; fast_sweeps 16 or 4 instead of 8 did not help.
DEFAULT_BLOCK = 1024
DEFAULT_FAST_SWEEPS = 8
DEFAULT_REMAINDER_SWEEPS = 64


def _check_inputs(boxes, scores, max_output, valid, classes=None):
    _check_boxes("boxes", boxes, ndim=2)
    n = jnp.shape(boxes)[0]
    if jnp.shape(scores) != (n,):
        raise ValueError(f"scores must have shape [N] = ({n},), got {tuple(jnp.shape(scores))}")
    if valid is not None and jnp.shape(valid) != (n,):
        raise ValueError(f"valid must have shape [N] = ({n},), got {tuple(jnp.shape(valid))}")
    if classes is not None and jnp.shape(classes) != (n,):
        raise ValueError(f"classes must have shape [N] = ({n},), got {tuple(jnp.shape(classes))}")
    if not isinstance(max_output, int) or isinstance(max_output, bool) or max_output < 0:
        raise ValueError(f"max_output must be a static int >= 0, got {max_output!r}")


def _valid_mask(scores, valid):
    ok = ~jnp.isnan(scores)
    if valid is not None:
        ok = ok & jnp.asarray(valid, dtype=bool)
    return ok


def _empty(max_output):
    return jnp.full((max_output,), -1, jnp.int32), jnp.zeros((), jnp.int32)


def _sort_desc(scores, ok):
    """Indices sorting valid boxes first by descending score; ties keep the lower index first."""
    n = scores.shape[0]
    neg = jnp.where(ok, -scores, 0).astype(jnp.float32)
    _, _, order = lax.sort((~ok, neg, lax.iota(jnp.int32, n)), num_keys=2, is_stable=True)
    return order


def _pack_rows(x):
    """Pack bool ``[N, ...]`` along axis 0 into uint32 words ``[ceil(N / 32), ...]`` (bit r of word w = row 32w+r)."""
    n = x.shape[0]
    pad = (-n) % 32
    x = jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1))
    x = x.reshape((x.shape[0] // 32, 32) + x.shape[1:]).astype(jnp.uint32)
    shifts = jnp.arange(32, dtype=jnp.uint32).reshape((1, 32) + (1,) * (x.ndim - 2))
    return jnp.sum(x << shifts, axis=1, dtype=jnp.uint32)


def _fixpoint_keep(b, ok, iou_threshold, same, packed=True, before=None, sweeps=1):
    """keep [N] bool: the greedy NMS answer as the fixed point of the sweep. ``before[j, i]``: box j ranks
    above box i (default: j < i, boxes already sorted). ``sweeps`` sweeps run per loop iteration; the loop
    stops after an iteration whose last sweep changed nothing (extra sweeps past the fixed point are no-ops)."""
    n = b.shape[0]
    if before is None:
        before = lax.broadcasted_iota(jnp.int32, (n, n), 0) < lax.broadcasted_iota(jnp.int32, (n, n), 1)
    sup = (_iou_pairs(b[:, None, :], b[None, :, :]) > iou_threshold) & before & ok[:, None]
    if same is not None:
        sup = sup & same
    if packed:
        # 32 suppressors per word: each sweep reads N * N / 8 bytes instead of N * N.
        sup_p = _pack_rows(sup)

        def suppressed(keep):
            return jnp.any((sup_p & _pack_rows(keep)[:, None]) != 0, axis=0)
    else:
        def suppressed(keep):
            return jnp.any(sup & keep[:, None], axis=0)

    def cond(c):
        return c[1]

    def body(c):
        keep, _ = c
        for _ in range(sweeps - 1):
            keep = ok & ~suppressed(keep)
        new = ok & ~suppressed(keep)
        return new, jnp.any(new != keep)

    keep, _ = lax.while_loop(cond, body, (ok, jnp.any(ok)))
    return keep


def _greedy_keep(b, ok, iou_threshold, cls, max_output):
    n = b.shape[0]
    idx = jnp.arange(n)

    def cond(c):
        k, alive, _ = c
        return (k < max_output) & jnp.any(alive)

    def body(c):
        k, alive, keep = c
        i = jnp.argmax(alive)  # sorted order: the first live box is the best one
        hit = _iou_pairs(b[i][None, :], b)[...] > iou_threshold
        if cls is not None:
            hit = hit & (cls == cls[i])
        alive = alive & ~hit & (idx != i)
        return k + 1, alive, keep.at[i].set(True)

    _, _, keep = lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), ok, jnp.zeros((n,), bool)))
    return keep


def _blocked_nms(b, ok, cls, iou_threshold, max_output, block, fast=True, fast_sweeps=DEFAULT_FAST_SWEEPS,
                 remainder_sweeps=DEFAULT_REMAINDER_SWEEPS):
    """``method="blocked"`` on score-sorted boxes: greedy NMS one window of ``block`` boxes at a time.

    The kept boxes so far are held compactly (at most ``max_output`` of them: ``[max_output, 4]``). A window's
    boxes are first tested against that list (one ``max_output x block`` IoU reduction, never stored), then
    resolved among themselves by the fixed point of a ``block x block`` sweep (as ``fixpoint``), and its kept
    boxes are appended in order; it does ``O((max_output + block) * windows * block)`` IoUs instead of
    ``N^2``, with no N x N matrix in memory.

    ``fast=False`` (what the CPU runs): windows are the consecutive blocks, each swept to its fixed point by a
    convergence loop, and the loop over blocks stops once max_output are kept.

    ``fast=True`` (an NVIDIA GPU): no host round trip on the way. A GPU while loop whose trip count XLA
    cannot know copies its condition to the host every iteration (an H200 sat idle ~40 us each time, 20 times
    per detector call: 0.8 of 11.2 ms). So each window gets ``fast_sweeps`` sweeps, unrolled, and keeps
    the part of it they settled: the sweep's boxes depend only on higher-ranked ones, so when the last sweep
    changed nothing before lane p (and changed lane p), lanes 0..p hold their final values; the next window
    starts after p (or after the whole window when nothing changed, the usual case). That is exact for any
    input. One loop of known trip count runs as many windows as there are blocks (the same work as one
    fast_sweeps-sweep pass over every block); only if some window stopped short does a while loop run the
    remaining windows with ``remainder_sweeps`` sweeps each, reading its condition back once per window
    (once in all when nothing is left).
    Returns (positions in sorted order ``int32[max_output]`` padded with N, number kept)."""
    n = b.shape[0]
    t = min(block, n)
    bp = jnp.pad(b, ((0, t), (0, 0)))  # a window may start anywhere before n
    okp = jnp.pad(ok, (0, t))
    cp = None if cls is None else jnp.pad(jnp.asarray(cls), (0, t))
    tri = lax.broadcasted_iota(jnp.int32, (t, t), 0) < lax.broadcasted_iota(jnp.int32, (t, t), 1)
    lane = lax.iota(jnp.int32, t)
    slot_ids = lax.iota(jnp.int32, max_output)

    def window(c, sweeps):
        start, m, kept_b, kept_c, pos = c
        cur = lax.dynamic_slice_in_dim(bp, start, t)
        okc = lax.dynamic_slice_in_dim(okp, start, t)
        hit = (_iou_pairs(kept_b[:, None, :], cur[None, :, :]) > iou_threshold) & (slot_ids < m)[:, None]
        cc = None
        if cp is not None:
            cc = lax.dynamic_slice_in_dim(cp, start, t)
            hit = hit & (kept_c[:, None] == cc[None, :])
        base = okc & ~jnp.any(hit, axis=0)
        same = None if cc is None else cc[:, None] == cc[None, :]
        if fast:
            keep, prev = _swept_keep(cur, base, iou_threshold, same, tri, sweeps)
            changed = keep != prev
            unsettled = jnp.any(changed)
            p = jnp.argmax(changed).astype(jnp.int32)  # the first lane the last sweep changed
            keep = keep & (~unsettled | (lane <= p))
            step = jnp.where(unsettled, p + 1, t)
        else:
            keep = _fixpoint_keep(cur, base, iou_threshold, same, packed=False, before=tri, sweeps=SWEEPS_PER_ITER)
            step = t
        # append this window's kept boxes (in order) after the m kept so far; slots past max_output drop
        slot = jnp.where(keep, m + jnp.cumsum(keep, dtype=jnp.int32) - 1, max_output)
        kept_b = kept_b.at[slot].set(cur, mode="drop")
        if cp is not None:
            kept_c = kept_c.at[slot].set(cc, mode="drop")
        pos = pos.at[slot].set(start + lane, mode="drop")
        return jnp.minimum(start + step, n), m + jnp.sum(keep, dtype=jnp.int32), kept_b, kept_c, pos

    state = (jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), jnp.zeros((max_output, 4), b.dtype),
             jnp.zeros((max_output,), jnp.int32 if cp is None else cp.dtype), jnp.full((max_output,), n, jnp.int32))
    if fast:  # one window per block with a known trip count: no condition read back
        state = lax.fori_loop(0, -(-n // t), lambda _, c: window(c, fast_sweeps), state)
    state = lax.while_loop(lambda c: (c[0] < n) & (c[1] < max_output), lambda c: window(c, remainder_sweeps),
                           state)
    return state[4], jnp.minimum(state[1], max_output)


def _swept_keep(b, ok, iou_threshold, same, before, sweeps):
    """``sweeps`` sweeps of the fixed-point iteration of :func:`_fixpoint_keep` (unpacked matrix), unrolled:
    (keep after the last sweep, keep before it). Where the two agree on lanes 0..p-1, lanes 0..p are final."""
    sup = (_iou_pairs(b[:, None, :], b[None, :, :]) > iou_threshold) & before & ok[:, None]
    if same is not None:
        sup = sup & same
    keep = prev = ok
    for _ in range(sweeps):
        prev, keep = keep, ok & ~jnp.any(sup & keep[:, None], axis=0)
    return keep, prev


def _rank_nms(boxes, scores, ok, classes, iou_threshold, max_output):
    """``method="rank"``: no sort. The order "j ranks above i" (higher score, ties to the lower index, valid
    boxes only) is a comparison folded into the suppression matrix's kernel; after the fixed point, a kept
    box's output slot is the number of kept boxes ranking above it (one fused N x N count) and one scatter
    writes the indices. Same answer as sorting first: the fixed point only depends on the order relation."""
    n = boxes.shape[0]
    sj, si = scores[:, None], scores[None, :]
    idx = lax.iota(jnp.int32, n)
    # Valid scores are never NaN, so == / > are a strict total order together with the index tie-break
    # (-0.0 == 0.0, as the sort's canonicalisation; -inf ties to the lower index, as the sort).
    before = ok[:, None] & ((sj > si) | ((sj == si) & (idx[:, None] < idx[None, :])))
    same = None if classes is None else jnp.asarray(classes)[:, None] == jnp.asarray(classes)[None, :]
    keep = _fixpoint_keep(boxes.astype(jnp.float32), ok, iou_threshold, same, packed=True, before=before,
                          sweeps=SWEEPS_PER_ITER)
    rank = jnp.sum(before & keep[:, None], axis=0, dtype=jnp.int32)  # kept boxes ranking above each box
    slot = jnp.where(keep & (rank < max_output), rank, max_output)
    out = jnp.full((max_output,), -1, jnp.int32).at[slot].set(idx, mode="drop")
    num = jnp.minimum(jnp.sum(keep, dtype=jnp.int32), max_output)
    return out, num


def _check_blocked(block, fast_sweeps, remainder_sweeps):
    for name, v in (("block", block), ("fast_sweeps", fast_sweeps), ("remainder_sweeps", remainder_sweeps)):
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name} must be a static int >= 1, got {v!r}")


def _nms_impl(boxes, scores, classes, iou_threshold, max_output, valid, method,
              blocked=(DEFAULT_BLOCK, DEFAULT_FAST_SWEEPS, DEFAULT_REMAINDER_SWEEPS)):
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    boxes = jnp.asarray(boxes)
    scores = jnp.asarray(scores)
    n = boxes.shape[0]
    if n:
        (boxes,) = fit_iou_range(boxes)  # huge coordinates: IoU without overflow, the same IoUs otherwise
    if n == 0 or max_output == 0:
        return _empty(max_output)
    if method == "auto" and 2 * max_output <= n:
        # The RPN's case (12000 -> 2000 in training, 6000 -> 1000 at test): the blocked loop stops once
        # max_output boxes are kept. H200, 8 images x 12000 -> 2000 under vmap, the whole proposal stage:
        # 2.32 ms against fixpoint_unrolled's 4.07 (top-k + decode alone: 0.37); 2-core CPU: 66 vs 158 ms.
        method = "blocked"
    if method == "auto":
        # One H100 run (BENCHMARKS.md): 8 sweeps per iteration beat 1 on the GPU at every size (2000 boxes:
        # 0.34 vs 0.46 ms, torchvision 0.46), while on the CPU the extra sweeps cost 2x at 6000 boxes.
        def pick(m):
            return lambda b, s: _nms_impl(b, s, classes, iou_threshold, max_output, valid, m, blocked)

        return jax.lax.platform_dependent(boxes, scores, cuda=pick("fixpoint_unrolled"), default=pick("fixpoint"))
    ok = _valid_mask(scores, valid)
    if method == "rank":
        return _rank_nms(boxes, scores.astype(jnp.float32), ok, classes, iou_threshold, max_output)
    order = _sort_desc(scores, ok)
    b = boxes[order].astype(jnp.float32)
    ok_s = ok[order]
    cls = None if classes is None else jnp.asarray(classes)[order]
    if method == "blocked":
        # The pass without host round trips where the computation runs on an NVIDIA GPU (see _blocked_nms).
        block, fast_sweeps, remainder_sweeps = blocked

        def run(fast):
            return lambda b_, ok_: _blocked_nms(b_, ok_, cls, iou_threshold, max_output, block, fast, fast_sweeps,
                                                remainder_sweeps)

        pos, num = jax.lax.platform_dependent(b, ok_s, cuda=run(True), default=run(False))
        out = jnp.where(pos < n, order[jnp.minimum(pos, n - 1)], -1).astype(jnp.int32)
        return out, num
    if method.startswith("fixpoint"):
        same = None if cls is None else cls[:, None] == cls[None, :]
        keep = _fixpoint_keep(b, ok_s, iou_threshold, same, packed=method != "fixpoint_bool",
                              sweeps=SWEEPS_PER_ITER if method == "fixpoint_unrolled" else 1)
    else:
        keep = _greedy_keep(b, ok_s, iou_threshold, cls, max_output)
    (pos,) = jnp.nonzero(keep, size=max_output, fill_value=n)
    out = jnp.where(pos < n, order[jnp.minimum(pos, n - 1)], -1).astype(jnp.int32)
    num = jnp.minimum(jnp.sum(keep, dtype=jnp.int32), max_output)
    return out, num


def nms(boxes, scores, iou_threshold, max_output: int, *, valid=None, method: str = "auto",
        block: int = DEFAULT_BLOCK, fast_sweeps: int = DEFAULT_FAST_SWEEPS,
        remainder_sweeps: int = DEFAULT_REMAINDER_SWEEPS):
    """Greedy hard NMS with torchvision's semantics.

    A box is dropped when its IoU with an already kept, higher-scoring box is > ``iou_threshold`` (strictly, as
    torchvision: a pair at exactly IoU == iou_threshold is kept; the seed's eq. (7) writes ">= T", which
    differs only on that boundary).
    NaN scores and boxes with ``valid == False`` are never kept and never suppress others. Equal scores are
    ranked by lower index first (torchvision leaves that order unspecified). Boxes with zero area have IoU 0
    with everything (see :func:`box_iou`), so they are kept unless another rule drops them.

    Args:
      boxes: ``[N, 4]`` float xyxy pixels.
      scores: ``[N]`` float.
      iou_threshold: float (may be traced).
      max_output: static int, size of the output.
      valid: optional ``[N]`` bool mask for padded inputs.
      method: "auto" (default: "blocked" when max_output <= N / 2, else "fixpoint_unrolled" where the
        computation runs on an NVIDIA GPU and "fixpoint" elsewhere), "blocked" (see :func:`_blocked_nms`),
        "fixpoint" (sorted, one sweep per iteration, bit-packed matrix), "rank" (no sort, 8 sweeps per loop
        iteration, slots by counting; see :func:`_rank_nms`), "fixpoint_unrolled" (sorted, 8 sweeps per loop
        iteration), "fixpoint_bool" (unpacked) or "greedy"; all return the same answer (see module docstring).
      block, fast_sweeps, remainder_sweeps: static ints >= 1, the "blocked" method's block size and sweeps per
        window on a GPU (see :func:`_blocked_nms`); speed knobs, the answer does not depend on them.
    Returns:
      ``(indices int32[max_output], num_valid int32[])``: indices into boxes of the kept boxes in descending
      score order, padded with -1; num_valid = min(number kept, max_output).
    Raises:
      ValueError: wrong shapes or ranks, bad max_output, method, block or sweeps.
    """
    _check_inputs(boxes, scores, max_output, valid)
    _check_blocked(block, fast_sweeps, remainder_sweeps)
    return _nms_impl(boxes, scores, None, iou_threshold, max_output, valid, method,
                     (block, fast_sweeps, remainder_sweeps))


def batched_nms(boxes, scores, classes, iou_threshold, max_output: int, *, valid=None,
                method: str = "auto", block: int = DEFAULT_BLOCK, fast_sweeps: int = DEFAULT_FAST_SWEEPS,
                remainder_sweeps: int = DEFAULT_REMAINDER_SWEEPS):
    """Class-aware NMS: boxes only suppress boxes of the same class, as torchvision's ``batched_nms``.

    torchvision gets there by offsetting each class's boxes by ``class * (max_coordinate + 1)``; this
    implementation masks cross-class pairs out of the suppression test instead, which gives the result that
    trick aims for without its float32 rounding at large offsets.

    Args:
      boxes: ``[N, 4]`` float xyxy; scores: ``[N]`` float; classes: ``[N]`` int class ids.
      iou_threshold, max_output, valid, method, block, fast_sweeps, remainder_sweeps: as :func:`nms`.
    Returns:
      ``(indices int32[max_output], num_valid int32[])`` over all classes, descending score order, -1 padded.
    Raises:
      ValueError: wrong shapes or ranks, bad max_output, method, block or sweeps.
    """
    _check_inputs(boxes, scores, max_output, valid, classes)
    _check_blocked(block, fast_sweeps, remainder_sweeps)
    return _nms_impl(boxes, scores, classes, iou_threshold, max_output, valid, method,
                     (block, fast_sweeps, remainder_sweeps))
