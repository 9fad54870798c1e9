"""Benchmark of jaxdet.ops against a NumPy reference and (where importable) torchvision.ops, in one run.

Prints one JSON object per line (also written to $OUT/bench_ops.jsonl when $OUT is set):
nms and soft_nms at 2000 and 6000 boxes (one image and a batch of 8), roi_align forward and forward+backward
for 8 x 300 RoIs on a 38 x 63 x 512 map, roi_pool forward. Times are medians in milliseconds per call.
Usage: PYTHONPATH=$PWD python3 experiments/bench_ops.py [--quick] [--roi-only] [--n=2000,6000]
(--quick: small CPU smoke run; --n: box counts for nms / soft_nms)
"""
from __future__ import annotations

import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxdet import ops

QUICK = "--quick" in sys.argv
LINES = []


def emit(**kw):
    line = json.dumps(kw, sort_keys=False)
    print(line, flush=True)
    LINES.append(line)
    if os.environ.get("OUT"):  # written as we go, so a run cut short still leaves its numbers
        with open(os.path.join(os.environ["OUT"], "bench_ops.jsonl"), "a") as fh:
            fh.write(line + "\n")


def section(fn):
    """Run one benchmark section; report a failure as a JSON line and carry on with the next."""
    try:
        fn()
    except Exception as e:  # a crash in one op must not hide the other numbers
        import traceback
        emit(kind="error", section=fn.__name__, error=f"{type(e).__name__}: {e}",
             trace=traceback.format_exc()[-2000:])


def median_ms(fn, reps):
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(ts))


def time_jax(f, *args, reps=30):
    jax.block_until_ready(f(*args))
    jax.block_until_ready(f(*args))
    return median_ms(lambda: jax.block_until_ready(f(*args)), reps)


def make_boxes(rng, n, hw=(600.0, 1000.0), clusters=30):
    """RPN-like proposals: jittered boxes around a few dozen objects, plus background clutter."""
    h, w = hw
    cx = rng.uniform(0, w, clusters)
    cy = rng.uniform(0, h, clusters)
    cs = np.exp(rng.uniform(np.log(24), np.log(300), clusters))
    k = rng.integers(0, clusters, n)
    bw = cs[k] * np.exp(rng.normal(0, 0.25, n))
    bh = cs[k] * np.exp(rng.normal(0, 0.25, n))
    x = cx[k] + rng.normal(0, 0.15, n) * cs[k]
    y = cy[k] + rng.normal(0, 0.15, n) * cs[k]
    boxes = np.stack([x - bw / 2, y - bh / 2, x + bw / 2, y + bh / 2], 1)
    boxes = np.clip(boxes, 0, [w, h, w, h]).astype(np.float32)
    boxes[:, 2:] = np.maximum(boxes[:, 2:], boxes[:, :2] + 1)
    return boxes, rng.random(n).astype(np.float32)


def np_iou_one(b, boxes):
    iw = np.maximum(np.minimum(b[2], boxes[:, 2]) - np.maximum(b[0], boxes[:, 0]), 0)
    ih = np.maximum(np.minimum(b[3], boxes[:, 3]) - np.maximum(b[1], boxes[:, 1]), 0)
    inter = iw * ih
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    return inter / ((b[2] - b[0]) * (b[3] - b[1]) + area - inter)


def np_nms(boxes, scores, thr):
    order = np.argsort(-scores, kind="stable")
    keep = []
    while order.size:
        i = order[0]
        keep.append(i)
        rest = order[1:]
        order = rest[np_iou_one(boxes[i], boxes[rest]) <= thr]
    return np.array(keep)


def np_soft_nms(boxes, scores, t, thr, max_output):
    s = scores.astype(np.float64).copy()
    live = s >= thr
    out = []
    while len(out) < max_output and live.any():
        m = int(np.argmax(np.where(live, s, -np.inf)))
        out.append(m)
        live[m] = False
        o = np_iou_one(boxes[m], boxes)
        s = np.where(live & (o >= t), s * (1 - o), s)
        live &= s >= thr
    return out


def np_roi_align(feat, boxes, bidx, ph, pw, scale, g):
    """Vectorised NumPy RoIAlign (aligned=False), torchvision's sampling."""
    n, h, w, c = feat.shape
    x1, y1, x2, y2 = (boxes[:, i] * scale for i in range(4))
    rw, rh = np.maximum(x2 - x1, 1), np.maximum(y2 - y1, 1)

    def axis(start, length, p, size):
        k = np.arange(p * g)
        co = start[:, None] + (k // g) * (length / p)[:, None] + ((k % g) + 0.5) * (length / p / g)[:, None]
        inside = (co >= -1) & (co <= size)
        co = np.maximum(co, 0)
        lo = np.floor(co).astype(np.int64)
        edge = lo >= size - 1
        lo = np.where(edge, size - 1, lo)
        hi = np.where(edge, size - 1, lo + 1)
        co = np.where(edge, lo, co)
        fr = co - lo
        return lo, hi, (1 - fr) * inside, fr * inside

    yl, yh, wyl, wyh = axis(y1, rh, ph, h)
    xl, xh, wxl, wxh = axis(x1, rw, pw, w)
    b = bidx[:, None, None]
    acc = 0
    for yi, wy in ((yl, wyl), (yh, wyh)):
        for xi, wx in ((xl, wxl), (xh, wxh)):
            acc = acc + feat[b, yi[:, :, None], xi[:, None, :]] * (wy[:, :, None] * wx[:, None, :])[..., None]
    return acc.reshape(len(boxes), ph, g, pw, g, c).mean(axis=(2, 4))


def main():
    rng = np.random.default_rng(0)
    backend = jax.default_backend()
    devs = [str(d) for d in jax.devices()]
    card = getattr(jax.devices()[0], "device_kind", "?")
    try:
        import torch
        import torchvision
        tv = torchvision.ops
        tdev = "cuda" if torch.cuda.is_available() else "cpu"
        tv_info = dict(torch=torch.__version__, torchvision=torchvision.__version__, torch_device=tdev,
                       torch_card=torch.cuda.get_device_name(0) if tdev == "cuda" else platform.processor())
    except Exception as e:  # torchvision is optional here
        tv, tdev, tv_info = None, None, dict(torchvision=f"unavailable: {type(e).__name__}: {e}")
    emit(kind="env", backend=backend, devices=devs, card=card, jax=jax.__version__, python=platform.python_version(),
         date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), quick=QUICK, **tv_info)

    def tsync():
        if tdev == "cuda":
            torch.cuda.synchronize()

    def time_torch(fn, reps=30):
        fn(), fn()
        tsync()

        def one():
            fn()
            tsync()
        return median_ms(one, reps)

    sizes = (2000,) if QUICK else (2000, 6000)
    for arg in sys.argv[1:]:
        if arg.startswith("--n="):
            sizes = tuple(int(v) for v in arg[4:].split(",") if v)
    if "--roi-only" in sys.argv:
        sizes = ()
    batch = 8
    thr = 0.7

    # ---------------- NMS ----------------
    def bench_nms():
        for n in sizes:
            cases = [make_boxes(rng, n) for _ in range(batch)]
            b1, s1 = cases[0]
            bb = np.stack([c[0] for c in cases])
            sb = np.stack([c[1] for c in cases])
            want = np_nms(b1, s1, thr)
            t_np = median_ms(lambda: np_nms(b1, s1, thr), 3)
            emit(kind="nms", impl="numpy", n=n, batch=1, ms=t_np, kept=int(len(want)))
            for method in ("fixpoint", "fixpoint_bool", "greedy"):
                for max_out in (n, 300):
                    if method != "greedy" and max_out != n:
                        continue
                    f1 = jax.jit(lambda b, s: ops.nms(b, s, thr, max_out, method=method))
                    fb = jax.jit(jax.vmap(lambda b, s: ops.nms(b, s, thr, max_out, method=method)))
                    idx, num = f1(b1, s1)
                    agree = bool(np.array_equal(np.asarray(idx)[:int(num)], want[:max_out]))
                    t1 = time_jax(f1, b1, s1)
                    t8 = time_jax(fb, bb, sb)
                    emit(kind="nms", impl=f"jax-{method}", backend=backend, n=n, max_output=max_out, batch=1, ms=t1,
                         matches_numpy=agree)
                    emit(kind="nms", impl=f"jax-{method}", backend=backend, n=n, max_output=max_out, batch=batch,
                         ms=t8, ms_per_image=t8 / batch)
            if tv is not None:
                tb, ts = torch.as_tensor(b1, device=tdev), torch.as_tensor(s1, device=tdev)
                tkeep = tv.nms(tb, ts, thr).cpu().numpy()
                emit(kind="nms", impl="torchvision", device=tdev, n=n, batch=1,
                     ms=time_torch(lambda: tv.nms(tb, ts, thr)), kept=int(len(tkeep)),
                     same_as_numpy=bool(np.array_equal(tkeep, want)))
                tbb = torch.as_tensor(bb.reshape(-1, 4), device=tdev)
                tsb = torch.as_tensor(sb.reshape(-1), device=tdev)
                tid = torch.arange(batch, device=tdev).repeat_interleave(n)
                emit(kind="nms", impl="torchvision-batched_nms(image id)", device=tdev, n=n, batch=batch,
                     ms=time_torch(lambda: tv.batched_nms(tbb, tsb, tid, thr)))
                tl = [(torch.as_tensor(c[0], device=tdev), torch.as_tensor(c[1], device=tdev)) for c in cases]
                t_loop = time_torch(lambda: [tv.nms(x, y, thr) for x, y in tl])
                emit(kind="nms", impl="torchvision-loop", device=tdev, n=n, batch=batch, ms=t_loop,
                     ms_per_image=t_loop / batch)
    section(bench_nms)

    # ---------------- soft-NMS ----------------
    def bench_soft_nms():
        max_out = 300
        for n in sizes:
            cases = [make_boxes(rng, n) for _ in range(batch)]
            b1, s1 = cases[0]
            bb = np.stack([c[0] for c in cases])
            sb = np.stack([c[1] for c in cases])
            want = np_soft_nms(b1, s1, 0.3, 0.001, max_out)
            t_np = median_ms(lambda: np_soft_nms(b1, s1, 0.3, 0.001, max_out), 3)
            emit(kind="soft_nms", impl="numpy-linear", n=n, max_output=max_out, batch=1, ms=t_np)
            for method in ("linear", "gaussian"):
                for unroll in ((1, 4, 8) if method == "linear" else (4,)):
                    kw = dict(method=method, iou_threshold=0.3, sigma=0.5, score_threshold=0.001, max_output=max_out,
                              unroll=unroll)
                    f1 = jax.jit(lambda b, s: ops.soft_nms(b, s, **kw))
                    fb = jax.jit(jax.vmap(lambda b, s: ops.soft_nms(b, s, **kw)))
                    extra = {}
                    if method == "linear":
                        idx = np.asarray(f1(b1, s1)[0])
                        extra["matches_numpy_first"] = int(np.argmin(np.append(idx[:len(want)] == want, False)))
                    t1 = time_jax(f1, b1, s1)
                    t8 = time_jax(fb, bb, sb)
                    emit(kind="soft_nms", impl=f"jax-{method}", backend=backend, unroll=unroll, n=n,
                         max_output=max_out, batch=1, ms=t1, speedup_vs_numpy=t_np / t1, **extra)
                    emit(kind="soft_nms", impl=f"jax-{method}", backend=backend, unroll=unroll, n=n,
                         max_output=max_out, batch=batch, ms=t8, ms_per_image=t8 / batch,
                         speedup_vs_numpy_per_image=t_np / (t8 / batch), target_ms_per_image=1.0)
    section(bench_soft_nms)

    # ---------------- RoI ops ----------------
    def bench_roi():
        nimg, r_per, (fh, fw, c), out, scale = batch, 300, (38, 63, 512), 7, 1.0 / 16
        if QUICK:
            nimg, r_per, c = 2, 20, 16
        feat = rng.normal(size=(nimg, fh, fw, c)).astype(np.float32)
        rois = np.concatenate([make_boxes(rng, r_per)[0] for _ in range(nimg)])
        bidx = np.repeat(np.arange(nimg, dtype=np.int32), r_per)
        gout = rng.normal(size=(len(rois), out, out, c)).astype(np.float32)
        for aligned in (False, True):
            fwd = jax.jit(lambda f, b, i: ops.roi_align(f, b, i, out, scale, 2, aligned))
            loss = lambda f, b, i, g: jnp.sum(ops.roi_align(f, b, i, out, scale, 2, aligned) * g)
            fb = jax.jit(jax.value_and_grad(loss))
            y = np.asarray(fwd(feat, rois, bidx))
            emit(kind="roi_align", impl="jax", backend=backend, aligned=aligned, rois=len(rois), map=[fh, fw, c],
                 pass_="fwd", ms=time_jax(fwd, feat, rois, bidx))
            emit(kind="roi_align", impl="jax", backend=backend, aligned=aligned, rois=len(rois), map=[fh, fw, c],
                 pass_="fwd+bwd", ms=time_jax(fb, feat, rois, bidx, gout))
            if tv is not None:
                tf = torch.as_tensor(feat, device=tdev).permute(0, 3, 1, 2).contiguous().requires_grad_(True)
                trois = torch.as_tensor(np.concatenate([bidx[:, None].astype(np.float32), rois], 1), device=tdev)
                tg = torch.as_tensor(gout, device=tdev).permute(0, 3, 1, 2).contiguous()
                ty = tv.roi_align(tf, trois, out, scale, 2, aligned)
                diff = float(np.abs(ty.detach().permute(0, 2, 3, 1).cpu().numpy() - y).max())

                def tfb():
                    tf.grad = None
                    tv.roi_align(tf, trois, out, scale, 2, aligned).backward(tg)
                g_jax = np.asarray(fb(feat, rois, bidx, gout)[1])
                tfb()
                gdiff = float(np.abs(tf.grad.permute(0, 2, 3, 1).cpu().numpy() - g_jax).max())
                with torch.no_grad():
                    t_f = time_torch(lambda: tv.roi_align(tf, trois, out, scale, 2, aligned))
                emit(kind="roi_align", impl="torchvision", device=tdev, aligned=aligned, rois=len(rois), pass_="fwd",
                     ms=t_f, max_abs_diff_vs_jax=diff)
                emit(kind="roi_align", impl="torchvision", device=tdev, aligned=aligned, rois=len(rois),
                     pass_="fwd+bwd", ms=time_torch(tfb), max_abs_grad_diff_vs_jax=gdiff)
        sel = slice(0, r_per)
        t_np = median_ms(lambda: np_roi_align(feat, rois[sel], bidx[sel], out, out, scale, 2), 1)
        emit(kind="roi_align", impl="numpy", aligned=False, rois=r_per, pass_="fwd", ms=t_np,
             note=f"{r_per} RoIs (one image), not {len(rois)}")

        pool = jax.jit(lambda f, b, i: ops.roi_pool(f, b, i, out, scale))
        ploss = jax.jit(jax.value_and_grad(lambda f, b, i, g: jnp.sum(ops.roi_pool(f, b, i, out, scale) * g)))
        yp = np.asarray(pool(feat, rois, bidx))
        emit(kind="roi_pool", impl="jax", backend=backend, rois=len(rois), pass_="fwd", ms=time_jax(pool, feat, rois,
                                                                                                      bidx, reps=10))
        emit(kind="roi_pool", impl="jax", backend=backend, rois=len(rois), pass_="fwd+bwd",
             ms=time_jax(ploss, feat, rois, bidx, gout, reps=10))
        if tv is not None:
            tf = torch.as_tensor(feat, device=tdev).permute(0, 3, 1, 2).contiguous()
            trois = torch.as_tensor(np.concatenate([bidx[:, None].astype(np.float32), rois], 1), device=tdev)
            ty = tv.roi_pool(tf, trois, out, scale)
            diff = float(np.abs(ty.permute(0, 2, 3, 1).cpu().numpy() - yp).max())
            emit(kind="roi_pool", impl="torchvision", device=tdev, rois=len(rois), pass_="fwd",
                 ms=time_torch(lambda: tv.roi_pool(tf, trois, out, scale)), max_abs_diff_vs_jax=diff)
    section(bench_roi)


if __name__ == "__main__":
    main()
