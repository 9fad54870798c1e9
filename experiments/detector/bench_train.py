"""Training throughput of the full detector through ``python -m jaxdet train``, on a synthetic COCO-format set.

    PYTHONPATH=$PWD python3 experiments/detector/bench_train.py --out $OUT [--preset vgg16_c4c5_2fc] [--steps 150]

1. Generates ``--num-images`` 480x640 shape images (experiments/detector/make_shapes_coco.py) on the machine; they are
   resized to 600x800 (shorter side 600) and padded into the (608, 800) bucket, one compile.
2. Runs the train command's code (``jaxdet.cli.main(["train", ...])``, what ``python -m jaxdet train`` runs)
   for ``--steps`` steps at the recipe's batch of 2 and reads its summary: steady-state images/s (steps that
   compiled are left out) and the input pipeline's share of step time (time the loop waited for a batch).
3. In the same process, the same compiled train step on one fixed device-resident batch ("bare step": no data
   loading, no logging), and the loader alone (batches/s with its threads), for comparison.

Prints JSON lines (with the device and card) and writes them to OUT/bench_train.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402


def main():
    ap = common.parser(__doc__)
    ap.add_argument("--out", default=".")
    ap.add_argument("--preset", default="vgg16_c4c5_2fc")
    ap.add_argument("--num-images", type=int, default=200)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--bare-steps", type=int, default=30)
    ap.add_argument("--set", dest="extra", nargs="*", default=[])
    a = ap.parse_args()
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import jax

    from make_shapes_coco import make_shapes_coco

    results = []

    def emit(d):
        results.append(d)
        print(json.dumps(d), flush=True)

    dev = jax.devices()[0]
    emit({"what": "device", "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
          "card": getattr(dev, "device_kind", str(dev)), "jax": jax.__version__})
    t0 = time.perf_counter()
    data = "/tmp/jaxdet_bench_shapes"
    ann, img_dir = make_shapes_coco(data, a.num_images, 480, 640, seed=0)
    emit({"what": "dataset", "images": a.num_images, "hw": [480, 640], "seconds": time.perf_counter() - t0})

    from jaxdet import cli
    from jaxdet import train as T
    from jaxdet.data.coco import load_coco
    from jaxdet.data.loader import TrainLoader
    from jaxdet.train_config import apply_overrides, default_config

    sets = [f"steps={a.steps}", f"batch_size={a.batch_size}", "checkpoint_every=1000000", "log_every=10",
            "progress=false", "loader_threads=8", "prefetch=6", "warmup_steps=50", "grad_clip_norm=10", *a.extra]
    workdir = f"/tmp/jaxdet_bench_run_{os.getpid()}"  # fresh: an old workdir would make the command resume
    import shutil

    shutil.rmtree(workdir, ignore_errors=True)
    from jaxdet.data import transforms as TR

    mc = apply_overrides(default_config(a.preset), sets).model
    padded_hw = TR.choose_bucket(TR.resized_hw(480, 640, TR.resize_scale(480, 640, mc.min_size, mc.max_size)),
                                 mc.shape_buckets)
    t0 = time.perf_counter()
    rc = cli.main(["train", "--preset", a.preset, "--train", ann, "--images-root", img_dir, "--workdir", workdir,
                   "--set", *sets])
    wall = time.perf_counter() - t0
    summ = json.load(open(os.path.join(workdir, "train_summary.json"))) if rc == 0 else {}
    log = [json.loads(ln) for ln in open(os.path.join(workdir, "train_log.jsonl"))]
    emit({"what": "jaxdet train (command)", "preset": a.preset, "rc": rc, "batch": a.batch_size, "steps": a.steps,
          "image_hw_padded": list(padded_hw), "img_per_s": summ.get("img_per_s"), "data_share": summ.get("data_share"),
          "compile_s": summ.get("compile_s"), "wall_s": wall, "last_loss": summ.get("last", {}).get("loss"),
          "log_img_per_s": [r["img_per_s"] for r in log][-5:], "log_data_share": [r["data_share"] for r in log][-5:],
          "set": sets})

    # The same compiled step, bare.
    cfg = apply_overrides(default_config(a.preset), sets)
    ds = load_coco(ann, img_dir)
    loader = TrainLoader(ds, batch_size=a.batch_size, min_size=cfg.model.min_size, max_size=cfg.model.max_size,
                         buckets=cfg.model.shape_buckets, max_gt=cfg.max_gt, seed=0, threads=8)
    mesh = T.make_mesh()
    from flax import nnx
    from jax.sharding import NamedSharding, PartitionSpec as P

    repl, data_sh = NamedSharding(mesh, P()), NamedSharding(mesh, P("batch"))
    model = T.init_model(cfg.model, ds.num_classes, cfg.seed)
    model.train()
    graphdef, params, rng_state, other = nnx.split(model, nnx.Param, nnx.RngState, ...)
    from jaxdet.train_config import make_optimizer

    tx, sched, _ = make_optimizer(cfg, loader.steps_per_epoch)
    state = jax.device_put((params, other, tx.init(params)), repl)
    jstep = T._STEP_CACHE[T._step_key(cfg, ds.num_classes, mesh)]
    b = loader.batch_at(0)
    batch = jax.device_put({k: b[k] for k in T._BATCH_KEYS}, data_sh)
    lr = jax.numpy.float32(1e-4)
    for i in range(3):
        *state, m = jstep(*state, batch, jax.numpy.int32(i), lr)
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for i in range(a.bare_steps):
        *state, m = jstep(*state, batch, jax.numpy.int32(i), lr)
    jax.block_until_ready((state, m))
    dt = time.perf_counter() - t0
    bare = a.bare_steps * a.batch_size / dt
    emit({"what": "bare train step (same compiled step, fixed device batch)", "batch": a.batch_size,
          "img_per_s": bare, "ms_per_step": 1e3 * dt / a.bare_steps})

    # The loader alone.
    it = loader.iterate(0, 60)
    next(it)
    t0 = time.perf_counter()
    n = sum(1 for _ in it)
    dt = time.perf_counter() - t0
    emit({"what": "loader alone (8 threads)", "img_per_s": n * a.batch_size / dt})
    cmd = results[2]
    if cmd.get("img_per_s"):
        emit({"what": "ratio", "command_over_bare_step": cmd["img_per_s"] / bare})
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "bench_train.json"), "w") as f:
        json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
