"""Benchmark of jaxdet.ops against NumPy references and (where importable) torchvision.ops, in one run.

Prints one JSON object per line (also appended to $OUT/bench_ops.jsonl when $OUT is set). Sections, in this
order (the RoI pool first: it is the open lever):
* roi_pool: forward and forward+backward on issue 2's workload (8 x 300 RoIs on 8 x 38 x 63 x 512, float32)
  and the detector's (8 x 1000 RoIs on 8 x 38 x 64 x 512, bfloat16): the previous default (full 2D sparse
  table), the table capped by ``max_bin`` (what the detector's head now passes), the same without the
  exactness test (what the lax.cond costs), ``method="rowexact"``, and torchvision (float32, same values)
  in the same process, with max differences to torchvision.
* nms at 2000 and 6000 boxes, one image and vmap over 8: methods rank, fixpoint_unrolled, fixpoint, blocked
  (every kept box; at >= 4000 boxes also blocked / fixpoint_unrolled keeping 2000, the RPN's case),
  torchvision nms / batched_nms / a loop; NumPy greedy.
* soft_nms (linear, T = 0.3, score threshold 0.001, 300 selections) at 2000 and 6000 boxes: ours at unroll
  1 / 4 / 8 and gaussian; two NumPy references: the same algorithm stopping after 300 selections, and the
  classic full O(N^2) linear soft-NMS of Bodla et al. (walks over all N boxes, rescoring the rest each step,
  no early stop), with ratios of ours (per image, batched over 8) to both.
* roi_align: previous / default flat / default per image (more variants with --roi-variants).
Times are medians in milliseconds per call (after two warm-up calls).

Usage: PYTHONPATH=$PWD python3 experiments/ops/bench_ops.py [--quick] [--budget-s=S] [--only=roi_pool,nms,...]
  [--n=2000,6000] [--roi-variants] [--channels=C]
  --quick: small CPU smoke run (tiny maps, 2000 boxes, few repetitions); the default where JAX has no GPU
  (--full: the GPU-sized workload on the CPU anyway).
  --budget-s: stop starting new measurements after S seconds (a "skipped" line names each one left out).
  --only: comma-separated sections among roi_pool, nms, soft_nms, roi_align (default: all, in that order).
  --roi-only: the old flag, = --only=roi_pool,roi_align.
  --roi-variants: also the losing variants (roi_align dense forms, roi_pool table1d, nms fixpoint_bool/greedy).
  --channels: override the RoI maps' channel count (CPU proxies).
  --direct-warps=1,2,8: also time roi_pool's direct kernel (per image) with these Triton warp counts
    (jaxdet.ops.roi.DIRECT_WARPS; GPU only); --direct-only: of roi_pool's JAX rows only the direct ones.
  --workload=issue|detector: only that RoI workload.
"""
from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402
from jaxdet import ops  # noqa: E402

ARGS = common.flags()
QUICK = "quick" in ARGS
if not QUICK and "full" not in ARGS and jax.default_backend() == "cpu":
    # the full workload is sized for a GPU (8 x 38 x 63 x 512 RoI maps, 6000-box NMS, 30 repetitions): over 10
    # minutes on a 2-core CPU before its first half is done
    print("bench_ops: no GPU, so the quick CPU run (--quick); --full runs the GPU-sized workload here anyway",
          file=sys.stderr, flush=True)
    QUICK = True
LINES = []
T_START = time.perf_counter()


def flag(name, default=None):
    return ARGS.get(name, default)


BUDGET_S = float(flag("budget-s", "inf"))
SECTIONS = ("roi_pool", "nms", "soft_nms", "roi_align")
ONLY = tuple(v for v in flag("only", ",".join(SECTIONS)).split(",") if v)
if "roi-only" in ARGS:
    ONLY = ("roi_pool", "roi_align")
VARIANTS = "roi-variants" in ARGS
REPS = 5 if QUICK else 30


def over_budget(what):
    """True (and a "skipped" line) once the run has used its --budget-s: measurements already started finish."""
    used = time.perf_counter() - T_START
    if used <= BUDGET_S:
        return False
    emit(kind="skipped", what=what, elapsed_s=round(used, 1), budget_s=BUDGET_S)
    return True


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


def time_jax(f, *args, reps=None):
    reps = reps or REPS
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


def np_soft_nms_full(boxes, scores, t, thr):
    """The classic O(N^2) linear soft-NMS (Bodla et al. 2017's reference loop, NumPy, float64): for each of the
    N positions, move the best remaining box there and rescale every box after it by (1 - IoU) where
    IoU >= t (the seed's eq. (8); Bodla's code uses >); no early stop. Returns the selected indices in order,
    those whose score at selection is >= thr (scores only fall, so they form a prefix)."""
    b = boxes.astype(np.float64).copy()
    s = scores.astype(np.float64).copy()
    idx = np.arange(len(s))
    n = len(s)
    for i in range(n):
        m = i + int(np.argmax(s[i:]))
        b[[i, m]], s[[i, m]], idx[[i, m]] = b[[m, i]], s[[m, i]], idx[[m, i]]
        o = np_iou_one(b[i], b[i + 1:])
        s[i + 1:] *= np.where(o >= t, 1.0 - o, 1.0)
    return idx[s >= thr].tolist()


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
        torch, tv, tdev, tv_info = None, None, None, dict(torchvision=f"unavailable: {type(e).__name__}: {e}")
    emit(kind="env", backend=backend, devices=devs, card=card, jax=jax.__version__, python=platform.python_version(),
         date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), quick=QUICK, budget_s=BUDGET_S, sections=ONLY,
         argv=sys.argv[1:], **tv_info)

    def tsync():
        if tdev == "cuda":
            torch.cuda.synchronize()

    def time_torch(fn, reps=None):
        fn(), fn()
        tsync()

        def one():
            fn()
            tsync()
        return median_ms(one, reps or REPS)

    sizes = tuple(int(v) for v in flag("n", "2000" if QUICK else "2000,6000").split(",") if v)
    batch = 8
    thr = 0.7

    # ---------------- RoI workloads (shared by roi_pool and roi_align) ----------------
    out, scale = 7, 1.0 / 16
    # "issue": issue 2's workload (8 x 300 RoIs, 8 x 38 x 63 x 512, float32). "detector": what the detector
    # pools at inference (8 x 1000 RoIs on its 608 x 1024 bucket's stride-16 map, bfloat16).
    workloads = [("issue", 8, 300, (38, 63, 512), "float32", False),
                 ("detector", 8, 1000, (38, 64, 512), "bfloat16", True)]
    if QUICK:
        workloads = [("issue", 2, 20, (38, 63, 16), "float32", False),
                     ("detector", 2, 30, (38, 64, 16), "bfloat16", True)]
    if flag("channels"):
        workloads = [(w, n, r, (fh, fw, int(flag("channels"))), d, a) for w, n, r, (fh, fw, _), d, a in workloads]
    if flag("workload"):
        workloads = [wl for wl in workloads if wl[0] == flag("workload")]
    roi_data = {}

    def roi_workload(wl, nimg, r_per, fh, fw, c, dtname):
        """Features, RoIs (RPN-like boxes clipped to the 608 x 1024 image), gradient seed, torch copies."""
        if wl in roi_data:
            return roi_data[wl]
        wrng = np.random.default_rng(1 if wl == "issue" else 2)
        dt = jnp.dtype(dtname)
        feat = jnp.asarray(wrng.normal(size=(nimg, fh, fw, c)).astype(np.float32)).astype(dt)
        feat32 = np.asarray(feat.astype(jnp.float32))  # the references see the same (rounded) values
        rois_pi = np.stack([make_boxes(wrng, r_per)[0] for _ in range(nimg)])  # [N, R, 4]
        rois = rois_pi.reshape(-1, 4)
        bidx = np.repeat(np.arange(nimg, dtype=np.int32), r_per)
        gout = jnp.asarray(wrng.normal(size=(len(rois), out, out, c)).astype(np.float32)).astype(dt)
        d = dict(feat=feat, feat32=feat32, rois_pi=rois_pi, rois=rois, bidx=bidx, gout=gout, torch=None)
        if tv is not None:
            d["torch"] = dict(
                rois=torch.as_tensor(np.concatenate([bidx[:, None].astype(np.float32), rois], 1), device=tdev),
                gout=torch.as_tensor(np.asarray(gout.astype(jnp.float32)), device=tdev).permute(0, 3, 1, 2)
                .contiguous())
        roi_data[wl] = d
        return d

    def torch_feat(d):
        return torch.as_tensor(d["feat32"], device=tdev).permute(0, 3, 1, 2).contiguous().requires_grad_(True)

    def time_jax_pair(kind, name, fn, d, rec, ref_y, ref_g, reps=20):
        """fwd and fwd+bwd of fn (features -> [R, ph, pw, C]) with differences to torchvision's outputs."""
        if over_budget(f"{kind}: {name} ({rec['workload']})"):
            return
        feat, gf = d["feat"], d["gout"].astype(jnp.float32)
        fwd = jax.jit(fn)
        fb = jax.jit(jax.value_and_grad(lambda f, g: jnp.sum(fn(f).astype(jnp.float32) * g)))
        rec = dict(kind=kind, impl=f"jax: {name}", **rec)
        if ref_y is not None:
            rec["max_abs_diff_vs_torchvision"] = float(np.abs(np.asarray(
                fwd(feat).astype(jnp.float32)).reshape(ref_y.shape) - ref_y).max())
            rec["max_abs_grad_diff_vs_torchvision"] = float(np.abs(np.asarray(
                fb(feat, gf)[1].astype(jnp.float32)) - ref_g).max())
        emit(pass_="fwd", ms=time_jax(fwd, feat, reps=reps), **rec)
        emit(pass_="fwd+bwd", ms=time_jax(fb, feat, gf, reps=reps), **rec)

    # ---------------- roi_pool ----------------
    def bench_roi_pool():
        from jaxdet.ops import roi as roi_mod

        for wl, nimg, r_per, (fh, fw, c), dtname, aligned in workloads:
            d = roi_workload(wl, nimg, r_per, fh, fw, c, dtname)
            rois, bidx = d["rois"], d["bidx"]
            common = dict(workload=wl, backend=backend, rois=len(rois), map=[nimg, fh, fw, c], dtype=dtname)
            # The detector head's bound: RoIs clipped to an image of at most (map + 1 cell) x stride.
            max_bin = ops.roi_pool_max_bin((fh + 1, fw + 1), out)
            ref_y = ref_g = None
            if tv is not None:
                tf, trois, tg = torch_feat(d), d["torch"]["rois"], d["torch"]["gout"]
                ty = tv.roi_pool(tf, trois, out, scale)
                ty.backward(tg)
                ref_y = ty.detach().permute(0, 2, 3, 1).cpu().numpy()
                ref_g = tf.grad.permute(0, 2, 3, 1).cpu().numpy()

                def tpb():
                    tf.grad = None
                    tv.roi_pool(tf, trois, out, scale).backward(tg)
                with torch.no_grad():
                    emit(kind="roi_pool", impl="torchvision", device=tdev, torch_dtype="float32", pass_="fwd",
                         ms=time_torch(lambda: tv.roi_pool(tf, trois, out, scale), 20), **common)
                emit(kind="roi_pool", impl="torchvision", device=tdev, torch_dtype="float32", pass_="fwd+bwd",
                     ms=time_torch(tpb, 20), **common)
            pv = [("direct (Pallas kernel), per image [N,R,4] (as the head calls it)",
                   dict(method="direct", per_image=True)),
                  ("direct (Pallas kernel)", dict(method="direct")),
                  ("previous default: full 2D table (table2d, max_bin=None)", dict(method="table2d")),
                  (f"table2d max_bin={max_bin} (detector head's bound; default path of the head)",
                   dict(method="table2d", max_bin=max_bin)),
                  (f"table2d max_bin={max_bin}, no fallback test (benchmark only)",
                   dict(method="table2d", max_bin=max_bin, fallback=False)),
                  (f"rowexact max_bin={max_bin}", dict(method="rowexact", max_bin=max_bin)),
                  (f"rowexact max_bin={max_bin}, no fallback test (benchmark only)",
                   dict(method="rowexact", max_bin=max_bin, fallback=False)),
                  (f"table2d max_bin={max_bin}, per image [N,R,4] (as the head calls it)",
                   dict(method="table2d", max_bin=max_bin, per_image=True))]
            if VARIANTS:
                pv.append(("table1d (before the 2D table)", dict(method="table1d")))
            if "--direct-only" in sys.argv:
                pv = [row for row in pv if row[1]["method"] == "direct"]
            for nw in (int(v) for v in (flag("direct-warps") or "").split(",") if v):
                pv.append((f"direct (Pallas kernel), per image, num_warps={nw}",
                           dict(method="direct", per_image=True, warps=nw)))
            for name, kw in pv:
                def one_pool(name=name, kw=dict(kw)):
                    keep_warps = roi_mod.DIRECT_WARPS
                    roi_mod.DIRECT_WARPS = kw.pop("warps", keep_warps)  # read when the kernel is traced
                    try:
                        pool_once(name, kw)
                    finally:
                        roi_mod.DIRECT_WARPS = keep_warps

                def pool_once(name, kw):
                    if kw.pop("per_image", False):
                        rois_pi = d["rois_pi"]
                        fn = lambda f: roi_mod._roi_pool(f, rois_pi, None, out, scale, **kw).reshape(  # noqa
                            -1, out, out, c)
                    else:
                        fn = lambda f: roi_mod._roi_pool(f, rois, bidx, out, scale, **kw)  # noqa: E731
                    time_jax_pair("roi_pool", name, fn, d, dict(common, **{k: str(v) for k, v in kw.items()}),
                                  ref_y, ref_g, reps=10 if kw.get("method") == "table1d" else 20)
                section(one_pool)

    # ---------------- NMS ----------------
    def bench_nms():
        methods = ("rank", "fixpoint_unrolled", "fixpoint", "blocked") + (
            ("fixpoint_bool", "greedy") if VARIANTS else ())
        for n in sizes:
            cases = [make_boxes(rng, n) for _ in range(batch)]
            b1, s1 = cases[0]
            bb = np.stack([c[0] for c in cases])
            sb = np.stack([c[1] for c in cases])
            want = np_nms(b1, s1, thr)
            t_np = median_ms(lambda: np_nms(b1, s1, thr), 3)
            emit(kind="nms", impl="numpy", n=n, batch=1, ms=t_np, kept=int(len(want)))
            t_tv = None
            if tv is not None:
                tb, ts = torch.as_tensor(b1, device=tdev), torch.as_tensor(s1, device=tdev)
                tkeep = tv.nms(tb, ts, thr).cpu().numpy()
                t_tv = time_torch(lambda: tv.nms(tb, ts, thr))
                emit(kind="nms", impl="torchvision", device=tdev, n=n, batch=1, ms=t_tv, kept=int(len(tkeep)),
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
            for method in methods:
                # the RPN's case keeps 2000 of 6000 / 12000 (where "auto" picks blocked): torchvision has no
                # max_output, so its time is the full nms either way
                trunc = (300,) if method == "greedy" else (
                    (2000,) if method in ("blocked", "fixpoint_unrolled") and n >= 4000 else ())
                for max_out in (n,) + trunc:
                    if over_budget(f"nms {method} n={n} max_output={max_out}"):
                        continue
                    f1 = jax.jit(lambda b, s, m=method, k=max_out: ops.nms(b, s, thr, k, method=m))
                    fb = jax.jit(jax.vmap(lambda b, s, m=method, k=max_out: ops.nms(b, s, thr, k, method=m)))
                    idx, num = f1(b1, s1)
                    agree = bool(np.array_equal(np.asarray(idx)[:int(num)], want[:max_out]))
                    t1 = time_jax(f1, b1, s1)
                    t8 = time_jax(fb, bb, sb)
                    extra = {} if t_tv is None else dict(torchvision_ms=t_tv, ratio_tv_over_jax=t_tv / t1)
                    emit(kind="nms", impl=f"jax-{method}", backend=backend, n=n, max_output=max_out, batch=1, ms=t1,
                         matches_numpy=agree, **extra)
                    emit(kind="nms", impl=f"jax-{method}", backend=backend, n=n, max_output=max_out, batch=batch,
                         ms=t8, ms_per_image=t8 / batch)

    # ---------------- soft-NMS ----------------
    def bench_soft_nms():
        soft_mod = sys.modules["jaxdet.ops.soft_nms"]  # the module (jaxdet.ops.soft_nms is also the function)
        warps0 = soft_mod.PALLAS_WARPS
        max_out = 300
        for n in sizes:
            cases = [make_boxes(rng, n) for _ in range(batch)]
            b1, s1 = cases[0]
            bb = np.stack([c[0] for c in cases])
            sb = np.stack([c[1] for c in cases])
            want = np_soft_nms(b1, s1, 0.3, 0.001, max_out)
            t_np = median_ms(lambda: np_soft_nms(b1, s1, 0.3, 0.001, max_out), 3)
            emit(kind="soft_nms", impl="numpy-linear (stops after 300 selections)", n=n, max_output=max_out,
                 batch=1, ms=t_np)
            t_full = None
            if not over_budget(f"soft_nms numpy full n={n}"):
                full = np_soft_nms_full(b1, s1, 0.3, 0.001)
                t_full = median_ms(lambda: np_soft_nms_full(b1, s1, 0.3, 0.001), 1 if n > 3000 or QUICK else 3)
                emit(kind="soft_nms", impl="numpy-linear full O(N^2) (Bodla et al., all N steps)", n=n, batch=1,
                     ms=t_full, selected=len(full), first_300_equal_to_stopping_reference=full[:max_out] == want)
            # impl "loop" at three unrolls, then the Pallas kernel (one program per image) at two warp counts
            forms = {"linear": [("loop", 1), ("loop", 4), ("loop", 8), ("pallas", 4), ("pallas", 8)],
                     "gaussian": [("loop", 4), ("pallas", 4)]}
            for method in ("linear", "gaussian"):
                for impl, knob in forms[method]:
                    name = f"unroll={knob}" if impl == "loop" else f"warps={knob}"
                    if over_budget(f"soft_nms {method} {impl} {name} n={n}"):
                        continue
                    if impl == "pallas" and backend != "gpu":
                        continue  # interpret mode off a GPU: not a speed
                    soft_mod.PALLAS_WARPS = knob if impl == "pallas" else soft_mod.PALLAS_WARPS
                    kw = dict(method=method, iou_threshold=0.3, sigma=0.5, score_threshold=0.001, max_output=max_out,
                              unroll=knob if impl == "loop" else 8, impl=impl)
                    f1 = jax.jit(lambda b, s, kw=kw: ops.soft_nms(b, s, **kw))
                    fb = jax.jit(jax.vmap(lambda b, s, kw=kw: ops.soft_nms(b, s, **kw)))
                    extra = {}
                    if method == "linear":
                        idx = np.asarray(f1(b1, s1)[0])
                        extra["matches_numpy_first"] = int(np.argmin(np.append(idx[:len(want)] == want, False)))
                    t1 = time_jax(f1, b1, s1)
                    t8 = time_jax(fb, bb, sb)
                    per = t8 / batch
                    tag = dict(soft_impl=impl, unroll=knob if impl == "loop" else None,
                               warps=knob if impl == "pallas" else None)
                    emit(kind="soft_nms", impl=f"jax-{method}", backend=backend, n=n, max_output=max_out, batch=1,
                         ms=t1, speedup_vs_numpy=t_np / t1, **tag, **extra)
                    ratios = dict(speedup_vs_numpy_per_image=t_np / per)
                    if t_full is not None:
                        ratios["speedup_vs_numpy_full_per_image"] = t_full / per
                    emit(kind="soft_nms", impl=f"jax-{method}", backend=backend, n=n, max_output=max_out,
                         batch=batch, ms=t8, ms_per_image=per, target_ms_per_image=1.0, numpy_stop300_ms=t_np,
                         numpy_full_ms=t_full, **tag, **ratios)
            soft_mod.PALLAS_WARPS = warps0
        # The detector's post-processing case: 2000 (box, class) candidates of 80 classes per image, 100
        # selections, class-aware, 8 images; the kernel's selections against the loop's.
        if over_budget("soft_nms detector workload"):
            return
        cases = [make_boxes(rng, 2000) for _ in range(batch)]
        bb = np.stack([c[0] for c in cases])
        sb = np.stack([c[1] for c in cases])
        cb = rng.integers(0, 80, size=sb.shape).astype(np.int32)
        outs = {}
        for impl in ("loop", "pallas") if backend == "gpu" else ("loop",):
            fb = jax.jit(jax.vmap(lambda b, s, c, impl=impl: ops.batched_soft_nms(
                b, s, c, max_output=100, impl=impl)))
            outs[impl] = [np.asarray(x) for x in fb(bb, sb, cb)]
            emit(kind="soft_nms", impl="jax-linear batched (classes)", workload="detector", soft_impl=impl,
                 backend=backend, n=2000, classes=80, max_output=100, batch=batch, ms=time_jax(fb, bb, sb, cb))
        if "pallas" in outs:
            (li, ls, _), (pi, ps, _) = outs["loop"], outs["pallas"]
            emit(kind="soft_nms_agreement", workload="detector", same_indices=bool(np.all(li == pi)),
                 max_abs_score_diff=float(np.max(np.abs(ls - ps))))

    # ---------------- roi_align ----------------
    def bench_roi_align():
        from jaxdet.ops import roi as roi_mod

        for wl, nimg, r_per, (fh, fw, c), dtname, aligned in workloads:
            d = roi_workload(wl, nimg, r_per, fh, fw, c, dtname)
            rois, bidx, rois_pi, feat32 = d["rois"], d["bidx"], d["rois_pi"], d["feat32"]
            common = dict(workload=wl, backend=backend, rois=len(rois), map=[nimg, fh, fw, c], dtype=dtname,
                          aligned=aligned)

            def flat(**kw):
                return lambda f: roi_mod._roi_align_flat(f, jnp.asarray(rois), jnp.asarray(bidx), out, out,
                                                         jnp.float32(scale), 2, aligned, **kw).astype(f.dtype)

            def per_image(**kw):
                z = jnp.zeros((r_per,), jnp.int32)
                one = lambda f, b: roi_mod._roi_align_flat(f[None], b, z, out, out, jnp.float32(scale), 2,  # noqa
                                                           aligned, **kw)
                return lambda f: jax.vmap(one)(f, jnp.asarray(rois_pi)).reshape(-1, out, out, c).astype(f.dtype)

            public_flat = lambda f: ops.roi_align(f, rois, bidx, out, scale, 2, aligned)  # noqa: E731
            public_pi = lambda f: ops.roi_align(f, rois_pi, None, out, scale, 2, aligned).reshape(  # noqa: E731
                -1, out, out, c)
            av = []
            if wl == "issue" or VARIANTS:  # on bf16 maps its autodiff scatter took 390 ms a call (H200)
                av.append(("previous (4 corner gathers, autodiff scatter) flat",
                           flat(method="gather_autodiff", gather="old")))
            av += [("roi_align default, flat [R,4] + batch index", public_flat),
                  ("roi_align default, per image [N,R,4]", public_pi)]
            if VARIANTS:
                av += [("gather fused fwd, autodiff scatter bwd, flat", flat(method="gather_autodiff")),
                       ("dense one-hot images, flat", flat(method="dense")),
                       ("gather_dense, old gather fwd, per image", per_image(method="gather_dense", gather="old")),
                       ("dense order h, per image", per_image(method="dense", order="h")),
                       ("dense order w, per image", per_image(method="dense", order="w")),
                       ("gather_dense bwd order w, per image", per_image(method="gather_dense", order="w")),
                       ("dense order h precision DEFAULT (tf32), per image",
                        per_image(method="dense", order="h", precision=jax.lax.Precision.DEFAULT))]
            ref_y = ref_g = None
            if tv is not None:
                tf, trois, tg = torch_feat(d), d["torch"]["rois"], d["torch"]["gout"]
                ty = tv.roi_align(tf, trois, out, scale, 2, aligned)
                ty.backward(tg)
                ref_y = ty.detach().permute(0, 2, 3, 1).cpu().numpy()
                ref_g = tf.grad.permute(0, 2, 3, 1).cpu().numpy()

                def tfb():
                    tf.grad = None
                    tv.roi_align(tf, trois, out, scale, 2, aligned).backward(tg)
                with torch.no_grad():
                    t_f = time_torch(lambda: tv.roi_align(tf, trois, out, scale, 2, aligned), 20)
                emit(kind="roi_align", impl="torchvision", device=tdev, torch_dtype="float32", pass_="fwd",
                     ms=t_f, **common)
                emit(kind="roi_align", impl="torchvision", device=tdev, torch_dtype="float32", pass_="fwd+bwd",
                     ms=time_torch(tfb, 20), **common)
                if dtname != "float32" and tdev == "cuda":
                    try:
                        th = tf.detach().half()
                        with torch.no_grad():
                            emit(kind="roi_align", impl="torchvision", device=tdev, torch_dtype="float16",
                                 pass_="fwd", **common,
                                 ms=time_torch(lambda: tv.roi_align(th, trois.half(), out, scale, 2, aligned), 20))
                    except Exception as e:
                        emit(kind="roi_align", impl="torchvision", torch_dtype="float16", error=str(e)[:200])
            for name, fn in av:
                section(lambda name=name, fn=fn: time_jax_pair("roi_align", name, fn, d, common, ref_y, ref_g))
            if wl == "issue" and not over_budget("roi_align numpy"):
                sel = slice(0, r_per)
                t_np = median_ms(lambda: np_roi_align(feat32, rois[sel], bidx[sel], out, out, scale, 2), 1)
                emit(kind="roi_align", impl="numpy", aligned=False, rois=r_per, pass_="fwd", ms=t_np,
                     note=f"{r_per} RoIs (one image), not {len(rois)}")

    benches = dict(roi_pool=bench_roi_pool, nms=bench_nms, soft_nms=bench_soft_nms, roi_align=bench_roi_align)
    for name in ONLY:
        if name not in benches:
            raise SystemExit(f"--only: unknown section {name!r}; choose from {SECTIONS}")
    for name in SECTIONS:
        if name in ONLY:
            section(benches[name])
    emit(kind="done", elapsed_s=round(time.perf_counter() - T_START, 1))


if __name__ == "__main__":
    main()
