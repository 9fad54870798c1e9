"""Weak scaling over devices: detector training images/s and MJX grasp validations/s on 1, 2, 4, 8 devices.

For each device count n (the subsets of ``jax.devices()`` that exist among --devices; the first n devices):

* training: the project's train step (``jaxdet.train.make_train_step``, jitted with the same shardings as
  ``jaxdet.train``: batch split over a 1-D ``"batch"`` mesh, parameters and optimizer state replicated,
  BatchNorm statistics and gradients over the global batch) on one fixed, device-resident global batch of
  ``n * --per-device-batch`` synthetic images (uint8, the preset's padded bucket for a 480x640 image, three
  random boxes each). Time: --steps steps after --warmup (the first compiles), ``block_until_ready`` at the end;
* validation: ``jaxhand.sharding.run_sharded`` (``shard_map`` of ``GraspValidator.run_mjx``) on
  ``n * --candidates-per-device`` jittered planner grasps of a 5 cm cube (``experiments/sim/bench_sim.py``'s
  candidates), the best of --repeat timed runs after the compiling one.

Efficiency (weak scaling) = (throughput_n / n) / throughput_1: 1.0 is perfect. One JSON line per measurement
(hardware first, a summary last); --out writes them all to a JSON file.

  python experiments/sim/bench_scaling.py --out results.json                   # GPUs: 1, 2, 4, 8 of them
  XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu \\
      python experiments/sim/bench_scaling.py --quick                           # CPU smoke run (4 fake devices)

Forced host devices share the same CPU cores, so a CPU smoke run checks the script end to end; its efficiency
says nothing about GPUs.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402

# The tests' tiny detector (64x64 images): the --quick training model.
QUICK_SET = ["min_size=64", "max_size=64", "buckets=[[64,64]]", "fusion_stride=8", "width=0.125", "norm=batch",
             "anchor_sizes=16,32,64", "roi_batch=64"]


def hardware() -> dict:
    devs = jax.devices()
    return dict(bench="scaling", **common.hardware(), process_count=jax.process_count(),
                device_kinds=sorted({d.device_kind for d in devs}))


def synthetic_batch(n: int, hw, num_classes: int, max_gt: int, seed: int = 0) -> dict:
    """``n`` uint8 images ``[n, H, W, 3]`` filling their bucket, three random boxes each (pixels)."""
    rng = np.random.default_rng(seed)
    h, w = hw
    boxes = np.zeros((n, max_gt, 4), np.float32)
    labels = np.zeros((n, max_gt), np.int32)
    mask = np.zeros((n, max_gt), bool)
    k = min(3, max_gt)
    size = rng.uniform(0.15, 0.5, (n, k, 2)) * np.array([w, h])
    x0 = rng.uniform(0, 1, (n, k)) * (w - size[..., 0])
    y0 = rng.uniform(0, 1, (n, k)) * (h - size[..., 1])
    boxes[:, :k] = np.stack([x0, y0, x0 + size[..., 0], y0 + size[..., 1]], -1)
    labels[:, :k] = rng.integers(1, num_classes + 1, (n, k))
    mask[:, :k] = True
    return {"images": rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8),
            "image_hw": np.tile(np.array([h, w], np.float32), (n, 1)), "gt_boxes": boxes, "gt_labels": labels,
            "gt_mask": mask}


def bench_train(a, counts, emit) -> list[dict]:
    from flax import nnx
    from jax.sharding import NamedSharding, PartitionSpec as P

    from jaxdet import train as T
    from jaxdet.data import transforms as TR
    from jaxdet.train_config import apply_overrides, default_config, make_optimizer

    sets = (QUICK_SET if a.quick else []) + list(a.set)
    cfg = apply_overrides(default_config(a.preset), sets)
    mc = cfg.model
    hw = TR.choose_bucket(TR.resized_hw(480, 640, TR.resize_scale(480, 640, mc.min_size, mc.max_size)),
                          mc.shape_buckets)
    rows = []
    base = None
    for n in counts:
        mesh = T.make_mesh(jax.devices()[:n])
        repl, data_sh = NamedSharding(mesh, P()), NamedSharding(mesh, P("batch"))
        model = T.init_model(mc, a.num_classes, cfg.seed)
        model.train()
        graphdef, params, rng_state, other = nnx.split(model, nnx.Param, nnx.RngState, ...)
        tx, _, _ = make_optimizer(cfg, 1000)
        state = jax.device_put((params, other, tx.init(params)), repl)
        step = jax.jit(T.make_train_step(graphdef, rng_state, cfg, tx, cfg.seed),
                       in_shardings=(repl, repl, repl, data_sh, repl, repl), out_shardings=(repl,) * 4,
                       donate_argnums=(0, 1, 2))
        gb = n * a.per_device_batch
        batch = jax.device_put(synthetic_batch(gb, hw, a.num_classes, cfg.max_gt), data_sh)
        lr = jnp.float32(1e-4)   # small: the loss stays finite for any number of steps on random images
        t0 = time.perf_counter()
        for i in range(max(a.warmup, 1)):
            *state, m = step(*state, batch, jnp.int32(i), lr)
        jax.block_until_ready((state, m))
        t_first = time.perf_counter() - t0
        t0 = time.perf_counter()
        for i in range(a.steps):
            *state, m = step(*state, batch, jnp.int32(i), lr)
        jax.block_until_ready((state, m))
        dt = time.perf_counter() - t0
        ips = a.steps * gb / dt
        base = ips if n == counts[0] and counts[0] == 1 else base
        row = dict(what="train", preset=a.preset, devices=n, global_batch=gb, per_device_batch=a.per_device_batch,
                   image_hw=list(hw), dtype=mc.dtype, steps=a.steps, ms_per_step=round(1e3 * dt / a.steps, 3),
                   img_per_s=round(ips, 3), img_per_s_per_device=round(ips / n, 3),
                   efficiency=round(ips / n / base, 4) if base else None,
                   compile_and_warmup_s=round(t_first, 2), loss=float(m["loss"]), set=sets)
        emit(row)
        rows.append(row)
        del state, batch, step
    return rows


def bench_sim(a, counts, emit) -> list[dict]:
    from bench_sim import jitter, make_object

    from jaxhand import grasp, objects, sim
    from jaxhand import hand as H
    from jaxhand.sharding import batch_mesh, run_sharded

    hand = H.paper_hand()
    spec = make_object("cube")
    pos = np.array([0.0, 0.0, objects.object_rest_z(spec)])
    plan = grasp.plan_grasps(hand, spec, pos)
    if a.quick:   # a short schedule: the smoke run checks the plumbing, not grasp quality
        cfg = sim.ValidationConfig(approach_steps=4, close_steps=8, lift_steps=8, hold_steps=2, disturb_steps=1)
    else:
        cfg = {"default": sim.default_config(), "fast": sim.fast_config()}[a.sim_config]
    v = sim.GraspValidator(hand, spec, object_pos=pos, config=cfg)
    rows = []
    base = None
    for n in counts:
        mesh = batch_mesh(jax.devices()[:n])
        b = n * a.candidates_per_device
        cands = jitter(plan.candidates, b, seed=0)
        last = {}
        tm = common.time_calls(lambda: run_sharded(v, cands, mesh=mesh), sync=lambda r: last.update(r=common.block(r)),
                               warmup=1, reps=max(a.repeat, 1))
        _, res = last["r"]
        t_first, t = tm.warmup_s, tm.min
        gps = b / t
        base = gps if n == counts[0] and counts[0] == 1 else base
        row = dict(what="validation", engine="mjx", devices=n, candidates=b,
                   candidates_per_device=a.candidates_per_device, steps=cfg.total_steps,
                   config="quick" if a.quick else a.sim_config, s=round(t, 4), grasps_per_s=round(gps, 2),
                   grasps_per_s_per_device=round(gps / n, 2), env_steps_per_s=round(gps * cfg.total_steps),
                   efficiency=round(gps / n / base, 4) if base else None, compile_and_first_s=round(t_first, 2),
                   success=float(np.mean(np.asarray(res.success))))
        emit(row)
        rows.append(row)
    return rows


def main(argv=None):
    ap = common.parser(__doc__)
    ap.add_argument("--devices", default="1,2,4,8", help="device counts to try (those that exist are run)")
    ap.add_argument("--preset", default="vgg16_c4c5_2fc")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="TrainConfig overrides")
    ap.add_argument("--per-device-batch", type=int, default=2, help="images per device (the recipe's 2 on one)")
    ap.add_argument("--num-classes", type=int, default=20)
    ap.add_argument("--steps", type=int, default=20, help="timed train steps")
    ap.add_argument("--warmup", type=int, default=3, help="untimed train steps (the first compiles)")
    ap.add_argument("--candidates-per-device", type=int, default=4096)
    ap.add_argument("--sim-config", default="default", choices=["default", "fast"])
    ap.add_argument("--repeat", type=int, default=2, help="timed validation runs after the compiling one")
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--skip-sim", action="store_true")
    ap.add_argument("--quick", action="store_true",
                    help="CPU smoke run: the tests' tiny detector (64x64), 26-step validation schedule, small "
                         "batches (overrides --preset/--steps/--candidates-per-device)")
    ap.add_argument("--out", default="")
    a = ap.parse_args(argv)
    if a.quick:
        a.preset, a.steps, a.warmup, a.candidates_per_device, a.repeat = "tiny", 5, 2, 4, 1
    want = sorted({int(s) for s in a.devices.split(",")})
    if not want or want[0] < 1:
        raise SystemExit("--devices must list positive counts")
    counts = [n for n in want if n <= jax.device_count()]
    results = []

    def emit(row):
        print(json.dumps(row), flush=True)
        results.append(row)

    emit(dict(hardware(), counts=counts, skipped=[n for n in want if n not in counts], quick=a.quick))
    tr = [] if a.skip_train else bench_train(a, counts, emit)
    sm = [] if a.skip_sim else bench_sim(a, counts, emit)
    emit(dict(what="summary", train_img_per_s={r["devices"]: r["img_per_s"] for r in tr},
              train_efficiency={r["devices"]: r["efficiency"] for r in tr},
              grasps_per_s={r["devices"]: r["grasps_per_s"] for r in sm},
              sim_efficiency={r["devices"]: r["efficiency"] for r in sm}))
    if a.out:
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        with open(a.out, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
