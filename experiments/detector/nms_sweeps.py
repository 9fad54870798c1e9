"""How many fixed-point sweeps each block of the RPN's ``blocked`` NMS needs, step by step of the benchmark's train
step: the number behind ``jaxdet.ops.nms.FAST_SWEEPS``, and how many windows the GPU pass then runs.

On an NVIDIA GPU the blocked NMS gives each window of ``BLOCK`` score-sorted boxes ``FAST_SWEEPS`` unrolled sweeps
and keeps the lanes they settled, starting the next window after them (see ``jaxdet.ops.nms._blocked_nms``):
one window per block when every block settles, more (each costing a window and a host read-back) when a block's
longest suppression chain is FAST_SWEEPS or longer. A block needs ``s`` sweeps when its s-th sweep is the first
that changes nothing. This script trains the model of ``experiments/detector/bench_detector.py``'s train step (the full
``vgg16_c4c5_2fc`` at 608 x 1024 unless ``--tiny``, random weights, random-normal images, the same synthetic
ground truth every step, SGD lr 1e-3), records the RPN's NMS inputs inside each jitted step
(``jax.debug.callback``: a host copy, so this is a measurement tool, not a benchmark) and replays them on the
host in float32 NumPy: the exact blocked algorithm with each block's sweep count (checked against jaxdet's
textbook NMS loop, ``method="greedy"``, on the first image of each step), and the GPU's windows with FAST_SWEEPS
sweeps each (checked against the replayed kept lists); jaxdet's own windowed pass is also run on the first image
on this backend and compared with the greedy loop.

Usage:
  PYTHONPATH=$PWD python3 experiments/detector/nms_sweeps.py [--steps=20] [--batch=2] [--dtype=float32] [--tiny]
      [--fast-sweeps=16] [--block=1024]
Prints one JSON line per step (max sweeps over the batch, per block; the most windows any image needed) and a
summary line.
"""
from __future__ import annotations

import importlib
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402

ARGS = common.flags()


def iou_pairs(a, b):
    """float32 IoU as jaxdet.ops.boxes._iou_pairs: a [M,4], b [N,4] -> [M,N]."""
    a, b = a[:, None, :], b[None, :, :]
    area_a = np.maximum(a[..., 2] - a[..., 0], 0) * np.maximum(a[..., 3] - a[..., 1], 0)
    area_b = np.maximum(b[..., 2] - b[..., 0], 0) * np.maximum(b[..., 3] - b[..., 1], 0)
    iw = np.maximum(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0)
    ih = np.maximum(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0)
    inter = iw * ih
    union = area_a + area_b - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0).astype(np.float32)


def replay(boxes, scores, valid, iou_threshold, max_output, block, sweeps=None):
    """The blocked NMS of one image replayed on the host.

    Sorted as jaxdet (valid boxes by descending score, ties to the lower index, invalid ones last). Each window
    of ``block`` sorted boxes is tested against the kept list (at most max_output) and then swept.
    ``sweeps=None``: the exact blocked algorithm, every block (also after max_output are kept) swept to its
    fixed point; returns (sweeps each block needed, kept box indices in kept order). ``sweeps=k``: the GPU's
    windows, k sweeps each, keeping the lanes up to the first one the last sweep changed and starting the next
    window after them (one window per block, then more while boxes are left and fewer than max_output are
    kept); returns (windows run, kept box indices)."""
    ok = np.asarray(valid, bool) & np.isfinite(scores)
    key = np.where(ok, -scores.astype(np.float64), np.inf)
    order = np.lexsort((np.arange(len(scores)), key))
    b, okv = boxes[order].astype(np.float32), ok[order]
    n = len(b)
    nb = -(-n // block)
    kept = np.zeros((0, 4), np.float32)
    kept_pos: list[int] = []
    counts: list[int] = []
    start, windows = 0, 0
    while windows < nb or (sweeps is not None and start < n and len(kept) < max_output):
        windows += 1
        cur, okc = b[start:start + block], okv[start:start + block]
        if len(cur) == 0:
            continue
        base = okc.copy()
        if len(kept):
            base &= ~np.any(iou_pairs(kept, cur) > iou_threshold, axis=0)
        t = len(cur)
        tri = np.arange(t)[:, None] < np.arange(t)[None, :]
        sup = (iou_pairs(cur, cur) > iou_threshold) & tri & base[:, None]
        keep = prev = base
        done = 0
        while sweeps is None or done < sweeps:
            done += 1
            prev, keep = keep, base & ~np.any(sup & keep[:, None], axis=0)
            if sweeps is None and np.array_equal(keep, prev):
                break
        counts.append(done)
        changed = keep != prev
        settled = t if not changed.any() else int(np.argmax(changed)) + 1
        idx = np.nonzero(keep[:settled])[0]
        room = max_output - len(kept)
        if room > 0:
            kept = np.concatenate([kept, cur[idx[:room]]])
            kept_pos += list(start + idx[:room])
        start = min(start + settled, n)
    return (counts if sweeps is None else windows), order[np.asarray(kept_pos, np.int64)]


def main():
    import jax
    import jax.numpy as jnp
    from flax import nnx

    import jaxdet
    import jaxdet.ops as ops
    from jaxdet import train as jtrain
    from jaxdet import train_config as tcm
    nms_mod = importlib.import_module("jaxdet.ops.nms")  # the module (jaxdet.ops.nms is also the function)

    tiny = "tiny" in ARGS
    steps = int(ARGS.get("steps", 20))
    b = int(ARGS.get("batch", 2))
    dtype = ARGS.get("dtype", "float32")
    h, w = (96, 128) if tiny else (600, 1000)
    hp, wp = (96, 128) if tiny else (608, 1024)
    k_cls = 3 if tiny else 80
    cfg = jaxdet.get_preset("tiny" if tiny else "vgg16_c4c5_2fc").replace(dtype=dtype)
    block = int(ARGS.get("block", nms_mod.BLOCK))
    fast = int(ARGS.get("fast-sweeps", nms_mod.FAST_SWEEPS))
    # this process's blocked NMS uses these (the train step on a GPU, and gpu_pass below on any backend)
    nms_mod.BLOCK, nms_mod.FAST_SWEEPS = block, fast
    print(json.dumps(dict(kind="env", jax=jax.__version__, device=str(jax.devices()[0]), features=cfg.features,
                          size=[hp, wp], batch=b, dtype=dtype, block=block, fast_sweeps=fast,
                          pre=cfg.rpn_pre_nms_top_n_train, post=cfg.rpn_post_nms_top_n_train)), flush=True)

    records: list = []

    @jax.jit
    def gpu_pass(bx, sc, va):
        """jaxdet's GPU form of the blocked NMS (the windows), run here on whatever backend this is."""
        ok = nms_mod._valid_mask(sc, va)
        order = nms_mod._sort_desc(sc, ok)
        pos, num = nms_mod._blocked_nms(bx[order].astype(jnp.float32), ok[order], None, cfg.rpn_nms_threshold,
                                        cfg.rpn_post_nms_top_n_train, block, fast=True)
        return jnp.where(pos < bx.shape[0], order[jnp.minimum(pos, bx.shape[0] - 1)], -1), num

    orig = ops.nms

    def spy(boxes, scores, iou_threshold, max_output, *, valid=None, method="auto"):
        jax.debug.callback(lambda bx, sc, va: records.append((np.asarray(bx), np.asarray(sc), np.asarray(va))),
                           boxes, scores, valid)
        return orig(boxes, scores, iou_threshold, max_output, valid=valid, method=method)

    ops.nms = spy  # the RPN calls jaxdet.ops.nms at trace time
    model = jaxdet.build(cfg, k_cls, rngs=nnx.Rngs(0))
    model.train()
    gd, params, rng_state, other = nnx.split(model, nnx.Param, nnx.RngState, ...)
    tc = tcm.TrainConfig(preset="x", model=cfg, batch_size=b)
    tx = tcm.make_optimizer(tc, 1000)[0]
    step_fn = jax.jit(jtrain.make_train_step(gd, rng_state, tc, tx, 0), donate_argnums=(0, 1, 2))
    opt_state = tx.init(params)
    rng = np.random.default_rng(0)
    big = 0.3 * min(h, w)
    xy = rng.uniform(0, [w - big, h - big], size=(b, 16, 2))
    wh = rng.uniform(big / 10, big, size=(b, 16, 2))
    gt = np.concatenate([xy, xy + wh], -1).astype(np.float32)
    mask = np.zeros((b, 16), bool)
    mask[:, :6] = True
    batch = {"images": jnp.asarray(rng.normal(size=(b, hp, wp, 3)).astype(np.float32)),
             "image_hw": jnp.asarray(np.tile([[h, w]], (b, 1)).astype(np.float32)),
             "gt_boxes": jnp.asarray(gt), "gt_labels": jnp.asarray(rng.integers(0, k_cls, (b, 16)), jnp.int32),
             "gt_mask": jnp.asarray(mask)}
    lr = jnp.float32(1e-3)
    worst_all, fallbacks, extra_windows = 0, 0, 0
    for i in range(steps):
        t0 = time.time()
        records.clear()
        params, other, opt_state, m = step_fn(params, other, opt_state, batch, jnp.int32(i), lr)
        loss = float(m["loss"])  # waits for the step and its callbacks
        imgs = []
        for bx, sc, va in records:  # one record per image, or one batched record (vmap of the callback)
            if bx.ndim == 3:
                imgs += [(bx[j], sc[j], va[j]) for j in range(bx.shape[0])]
            else:
                imgs.append((bx, sc, va))
        per_block, match, most_windows = None, None, 0
        for bx, sc, va in imgs:
            args = (bx, sc, va, cfg.rpn_nms_threshold, cfg.rpn_post_nms_top_n_train, block)
            counts, kept = replay(*args)
            nwin, kept_w = replay(*args, sweeps=fast)
            if not np.array_equal(kept_w, kept):
                raise AssertionError(f"step {i}: the windowed replay kept other boxes than the blocked one")
            most_windows = max(most_windows, nwin)
            if match is None:  # the replays checked against jaxdet's textbook NMS loop on the first image
                ref, num = orig(jnp.asarray(bx), jnp.asarray(sc), cfg.rpn_nms_threshold,
                                cfg.rpn_post_nms_top_n_train, valid=jnp.asarray(va), method="greedy")
                match = np.array_equal(np.asarray(ref)[:int(num)], kept)
                gidx, gnum = gpu_pass(jnp.asarray(bx), jnp.asarray(sc), jnp.asarray(va))
                gpu_match = int(gnum) == int(num) and np.array_equal(np.asarray(gidx), np.asarray(ref))
            per_block = counts if per_block is None else [max(x, y) for x, y in zip(per_block, counts)]
        worst = max(per_block)
        worst_all = max(worst_all, worst)
        fallbacks += worst > fast
        extra_windows = max(extra_windows, most_windows - len(per_block))
        print(json.dumps(dict(kind="step", step=i, loss=round(loss, 4), images=len(imgs), max_sweeps=worst,
                              per_block=per_block, replay_matches_jaxdet=bool(match),
                              converged_at_fast=worst <= fast,
                              gpu_windows=most_windows, blocks=len(per_block), jax_gpu_pass_matches=gpu_match,
                              seconds=round(time.time() - t0, 1))), flush=True)
    print(json.dumps(dict(kind="summary", steps=steps, max_sweeps=worst_all, fast_sweeps=fast,
                          steps_with_an_unsettled_block=fallbacks, most_extra_windows=extra_windows)), flush=True)


if __name__ == "__main__":
    main()
