"""Where the detector's GPU time goes, kernel by kernel: a JAX profiler trace of batch-8 bf16 inference and of
the train step (the setup of bench_detector.py), summed per kernel name.

Usage:
  PYTHONUNBUFFERED=1 PYTHONPATH=$PWD python3 experiments/detector/profile_detector.py [--tiny]
      [--modes=infer,train[,infer_pipelined,train_pipelined,train_pipelined_devargs,
      train_pipelined_nodonate,train_inflight1]]
      [--set=FIELD=VALUE ...] [--top=40] [--reps=3] [--hlo]
  --tiny: CPU check with the tiny preset at 96 x 128. infer_pipelined / train_pipelined: the calls launched
  without waiting for each, as bench_detector.py's pipelined rates; train_pipelined_devargs: the same with the
  step index and learning rate made on the device beforehand (no host-to-device copy per call);
  train_pipelined_nodonate: with nothing donated;
  train_inflight1: jaxdet.train's loop (launch step i, then fetch step i - 1's metrics). --set takes ModelConfig
  fields as ``jaxdet train --set`` does, the implementation section included (``--set=impl.pool_bwd=reduce``,
  ``--set=impl.relu_grad=input``: the forms they replaced, for A/B profiles).
  Prints JSON lines: per mode the wall time per call, the GPU busy time per call, the top kernels (name, calls
  and ms per call, share of the busy time, the HLO op XLA names for it when the trace carries one), the GPU's
  idle time between kernels and its largest gaps by the kernels around them; the same lines go to
  $OUT/profile_detector.jsonl and the raw trace (perfetto JSON) to $OUT/trace_<mode>.json.gz; --hlo writes the
  train step's optimized HLO to $OUT/train_step_hlo.txt.
"""
from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import shutil
import sys
import tempfile
import time

import numpy as np
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402

ARGS = {}
SETS = []
for a in sys.argv[1:]:
    k, _, v = a.lstrip("-").partition("=")
    if k == "set":
        SETS.append(v)
    elif k == "switch":
        raise SystemExit("--switch is gone: implementation choices are ModelConfig.impl fields, e.g. "
                         "--set=impl.pool_bwd=reduce")
    else:
        ARGS[k] = v or "1"
TINY = "tiny" in ARGS
MODES = ARGS.get("modes", "infer,train").split(",")
TOP = int(ARGS.get("top", 40))
K = 3 if TINY else 80
H, W = (96, 128) if TINY else (600, 1000)
HP, WP = (96, 128) if TINY else (608, 1024)
B = 2 if TINY else 8
REPS = int(ARGS.get("reps", 3))


emit = common.emitter("profile_detector.jsonl")


def kernels(trace_path):
    """{name: [total_us, calls, hlo_op]} over the device's kernel events of a perfetto trace, and the busy
    time (us) they cover."""
    with gzip.open(trace_path, "rt") as fh:
        tr = json.load(fh)
    events = tr["traceEvents"] if isinstance(tr, dict) else tr
    procs = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    dev = {p for p, n in procs.items() if "GPU" in n or "/device:" in n}
    threads = {(e["pid"], e["tid"]): e["args"]["name"] for e in events
               if e.get("ph") == "M" and e.get("name") == "thread_name"}
    streams = {pt for pt, n in threads.items() if pt[0] in dev and "stream" in n.lower()}
    emit(kind="trace_layout", device_processes=sorted(procs[p] for p in dev),
         device_threads=sorted({n for pt, n in threads.items() if pt[0] in dev})[:12])
    out = collections.defaultdict(lambda: [0.0, 0, ""])
    spans = []
    for e in events:
        if e.get("ph") != "X" or e.get("pid") not in dev:
            continue
        if streams and (e["pid"], e["tid"]) not in streams:
            continue
        rec = out[e["name"]]
        rec[0] += float(e.get("dur", 0))
        rec[1] += 1
        args = e.get("args", {})
        rec[2] = rec[2] or str(args.get("hlo_op", args.get("long_name", "")))[:160]
        spans.append((float(e["ts"]), float(e["ts"]) + float(e.get("dur", 0)), e["name"]))
    busy, end, last = 0.0, None, ""
    gaps = collections.defaultdict(lambda: [0.0, 0])  # (kernel before, kernel after) -> [idle us, count]
    for s, t, name in sorted(spans):  # union of the kernel intervals (streams may overlap)
        if end is None or t > end:
            if end is not None and s > end:
                g = gaps[(last[:60], name[:60])]
                g[0] += s - end
                g[1] += 1
            busy += t - (s if end is None else max(s, end))
            end, last = t, name
    return out, busy, gaps


def main():
    import jax
    import jax.numpy as jnp
    from flax import nnx

    import jaxdet
    from jaxdet import train as jtrain
    from jaxdet import train_config as tcm

    preset = "tiny" if TINY else "vgg16_c4c5_2fc"
    cfg = tcm.apply_overrides(tcm.default_config(preset), ["dtype=bfloat16"] + SETS).model
    emit(kind="env", jax=jax.__version__, device=jax.devices()[0].device_kind, sets=SETS,
         impl=cfg.to_dict()["impl"], xla_flags=os.environ.get("XLA_FLAGS", ""))
    model = jaxdet.build(cfg, K, rngs=nnx.Rngs(0))
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(B, HP, WP, 3)).astype(np.float32))
    hw = jnp.asarray(np.tile([[H, W]], (B, 1)).astype(np.float32))
    out_dir = os.environ.get("OUT")

    def profile(mode, call, finish=None):
        """``call()`` REPS times, timed and traced; ``finish`` (pipelined modes): ``call()`` returns without
        waiting and ``finish(last result)`` waits once at the end, as a training loop that does not block."""
        returns = []  # host seconds until each call() returned (pipelined: the dispatch alone, if it is async)

        def run():
            out = None
            for _ in range(REPS):
                t = time.perf_counter()
                out = call()
                returns.append(time.perf_counter() - t)
            if finish is not None:
                finish(out)

        run()
        returns.clear()
        t0 = time.perf_counter()
        run()
        wall = (time.perf_counter() - t0) / REPS
        ret_ms = [round(r * 1e3, 2) for r in returns]
        tmp = tempfile.mkdtemp()
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            run()
        path = glob.glob(os.path.join(tmp, "**", "*perfetto_trace.json.gz"), recursive=True)
        if not path:
            emit(kind="error", mode=mode, error=f"no perfetto trace under {tmp}")
            return
        if out_dir:
            shutil.copy(path[0], os.path.join(out_dir, f"trace_{mode}.json.gz"))
        ks, busy, gaps = kernels(path[0])
        emit(kind="profile", mode=mode, batch=B, wall_ms=round(wall * 1e3, 3),
             gpu_busy_ms=round(busy / REPS / 1e3, 3), kernels=len(ks),
             launches=int(sum(v[1] for v in ks.values()) / REPS), call_return_ms=ret_ms)
        total = sum(v[0] for v in ks.values()) or 1.0
        for name, (us, calls, hlo) in sorted(ks.items(), key=lambda kv: -kv[1][0])[:TOP]:
            emit(kind="kernel", mode=mode, name=name[:120], ms_per_call=round(us / REPS / 1e3, 4),
                 calls_per_call=calls / REPS, share=round(us / total, 4), hlo_op=hlo)
        # where the GPU waits: idle time between consecutive kernels, by the pair around it (the pair that
        # spans two calls shows REPS - 1 times: the host's time between calls)
        emit(kind="idle", mode=mode, idle_ms=round(sum(v[0] for v in gaps.values()) / REPS / 1e3, 3))
        for (a, b), (us, n) in sorted(gaps.items(), key=lambda kv: -kv[1][0])[:TOP // 2]:
            emit(kind="gap", mode=mode, before=a, after=b, ms_per_call=round(us / REPS / 1e3, 4),
                 count_per_call=round(n / REPS, 2), mean_us=round(us / n, 1))

    if "infer" in MODES:
        st = jaxdet.cast_for_inference(model)
        gd = nnx.graphdef(model)

        @jax.jit
        def fwd(st, x, hw):
            m = nnx.merge(gd, st)
            m.eval()
            return m.detect_batch(x, hw)

        profile("infer", lambda: jax.block_until_ready(fwd(st, x, hw)))
        if "infer_pipelined" in MODES:  # calls launched back to back: the host's time per call hidden or not
            profile("infer_pipelined", lambda: fwd(st, x, hw), jax.block_until_ready)
    if "train" in MODES:
        import dataclasses

        model.train()
        gd, params, rng_state, other = nnx.split(model, nnx.Param, nnx.RngState, ...)
        tc = dataclasses.replace(tcm.default_config(preset), model=cfg, batch_size=B)
        tx = tcm.make_optimizer(tc, 1000)[0]
        step_fn = jax.jit(jtrain.make_train_step(gd, rng_state, tc, tx, 0), donate_argnums=(0, 1, 2))
        opt_state = tx.init(params)
        big = 0.3 * min(H, W)
        xy = rng.uniform(0, [W - big, H - big], size=(B, 16, 2))
        wh = rng.uniform(big / 10, big, size=(B, 16, 2))
        mask = np.zeros((B, 16), bool)
        mask[:, :6] = True
        batch = {"images": x, "image_hw": hw, "gt_boxes": jnp.asarray(np.concatenate([xy, xy + wh], -1), jnp.float32),
                 "gt_labels": jnp.asarray(rng.integers(0, K, size=(B, 16)), jnp.int32), "gt_mask": jnp.asarray(mask)}
        carry = [params, other, opt_state]
        counter = iter(range(10**6))

        def launch():
            p, o, s, m = step_fn(carry[0], carry[1], carry[2], batch, jnp.int32(next(counter)), jnp.float32(1e-3))
            carry[:] = [p, o, s]
            return m

        if "hlo" in ARGS and out_dir:  # the optimized HLO of the train step, to name the fusions of the profile
            text = step_fn.lower(carry[0], carry[1], carry[2], batch, jnp.int32(0), jnp.float32(1e-3)).compile().as_text()
            with open(os.path.join(out_dir, "train_step_hlo.txt"), "w") as fh:
                fh.write(text)
        profile("train", lambda: jax.block_until_ready(launch()))
        if "train_pipelined" in MODES:  # the same steps launched back to back (bench_detector's pipelined rate)
            profile("train_pipelined", launch, jax.block_until_ready)
        if "train_pipelined_devargs" in MODES:  # the same, step index and learning rate already on the device
            idx = [jnp.int32(i) for i in range(10**4, 10**4 + 4 * REPS)]
            lr = jnp.float32(1e-3)
            jax.block_until_ready((idx, lr))
            it = iter(idx)

            def launch_dev():
                p, o, s, m = step_fn(carry[0], carry[1], carry[2], batch, next(it), lr)
                carry[:] = [p, o, s]
                return m

            profile("train_pipelined_devargs", launch_dev, jax.block_until_ready)
        if "train_pipelined_nodonate" in MODES:  # the same without donating params / state / optimizer state
            step_nd = jax.jit(jtrain.make_train_step(gd, rng_state, tc, tx, 0))

            def launch_nd():
                p, o, s, m = step_nd(carry[0], carry[1], carry[2], batch, jnp.int32(next(counter)),
                                     jnp.float32(1e-3))
                carry[:] = [p, o, s]
                return m

            jax.block_until_ready(launch_nd())
            profile("train_pipelined_nodonate", launch_nd, jax.block_until_ready)
        if "train_inflight1" in MODES:  # jaxdet.train's loop: launch step i, then wait for step i - 1's metrics
            prev = [None]

            def launch_one():
                m = launch()
                if prev[0] is not None:
                    jax.device_get(prev[0])
                prev[0] = m
                return m

            profile("train_inflight1", launch_one, jax.block_until_ready)


if __name__ == "__main__":
    main()
