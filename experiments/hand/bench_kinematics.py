"""Benchmark: hand FK (all 21 joint frames) and batched fingertip IK, JAX vs pytorch_kinematics on the URDF export.

Prints one JSON line per measurement and writes them all to $OUT/bench_kinematics.json (if $OUT is set).

    PYTHONUNBUFFERED=1 PYTHONPATH=$PWD python3 experiments/hand/bench_kinematics.py [--quick] [--budget-s 250]

JAX: ``hand.fk(q, method=m).frames`` ``[N, 21, 4, 4]`` for every method (``auto`` = the Pallas kernel on CUDA,
``staged`` on CPU; ``--fk-variants`` also sweeps the kernel's hands-per-program / warps) and ``jaxhand.ik.solve`` (wrist held at 0, five fingertip targets per
solve, num_seeds=8, max_iters=30, tol=1 mm) on targets made by FK of random in-limit poses. Reference:
pytorch_kinematics 0.10.0 on ``jaxhand.urdf.hand_urdf(hand)``: ``Chain.forward_kinematics`` (all links) and
``PseudoInverseIK`` per finger (palm -> fingertip serial chain, 10 retries x 30 iterations, pos tol 1 mm,
rotation tolerance set to 1e3 rad so only position decides convergence, early stop when any retry converged,
regularization 1e-6: its default 1e-9 makes the 6x6 J J^T of a 4-joint finger singular in float32),
on goal poses from FK of random in-limit finger poses. One five-fingertip solve = 5 such finger solves, so
``pk_hand_solves_per_s = pk_finger_solves_per_s / 5`` is the number compared with ours.
Sizes: CPU 1k and 64k; GPU 1k, 64k, 1M (pk IK at most 64k).
"""
from __future__ import annotations

import json
import os
import sys
import time
import types
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402

# Nothing here renders. jaxhand (its simulator module) and pytorch_kinematics (its MJCF loader) both import mujoco,
# whose GL set-up runs at import time and on a headless box with MUJOCO_GL=egl can raise an error that is not an
# ImportError; "disable" skips the GL set-up entirely.
os.environ["MUJOCO_GL"] = "disable"

T0 = time.time()
RESULTS = []


def emit(**kw):
    kw["t_elapsed_s"] = round(time.time() - T0, 1)
    line = json.dumps(kw)
    print(line, flush=True)
    RESULTS.append(kw)
    out = os.environ.get("OUT")
    if out:
        with open(os.path.join(out, "bench_kinematics.json"), "w") as f:
            json.dump(RESULTS, f, indent=1)


def timeit(fn, sync, reps=5, min_time=0.5):
    """Median seconds of ``fn()`` then ``sync()``: one warm-up call; one timed call if that took > 3 s (CPU);
    else up to ``reps``, stopping after ``4 * min_time`` s once two are done."""
    return common.time_calls(fn, sync=lambda _: sync(), warmup=1, reps=reps, max_s=min_time * 4, slow_s=3.0).median


def rand_q(lo, hi, n, rng, wrist=0.0):
    q = lo + (hi - lo) * rng.random((n, 21))
    if wrist is not None:
        q[:, 0] = wrist
    return q.astype(np.float32)


FK_GPU_METHODS = ("auto", "pallas", "staged", "unrolled", "cs")
FK_CPU_METHODS = ("auto", "staged", "unrolled", "cs")     # "pallas" runs in interpret mode on a CPU (slow)
SLOW_COMPILE = ()              # methods measured at the largest batch only


def bench_jax(platform, sizes, ik_sizes, budget, methods):
    import jax
    import jax.numpy as jnp
    from jaxhand import ik
    from jaxhand.hand import paper_hand

    dev = jax.devices(platform)[0]
    hand = jax.device_put(paper_hand("right"), dev)
    lo, hi = np.asarray(hand.lower, np.float64), np.asarray(hand.upper, np.float64)
    rng = np.random.default_rng(0)
    fks = {m: jax.jit(lambda h, q, m=m: h.fk(q, method=m).frames) for m in methods}
    tips = jax.jit(lambda h, q: h.fingertips(q))
    maxdiff = jax.jit(lambda a, b: jnp.max(jnp.abs(a - b)))
    solve = jax.jit(lambda h, t, k: ik.solve(h, t, k, wrist_target=0.0, num_seeds=8, max_iters=30, tol=1e-3))
    for n in sizes:
        if time.time() - T0 > budget:
            emit(kind="skipped", what="jax fk", platform=platform, batch=n, reason="time budget")
            continue
        q = jax.device_put(jnp.asarray(rand_q(lo, hi, n, rng, wrist=None)), dev)
        box = {}
        ref = jax.block_until_ready(fks["staged"](hand, q)) if "staged" in fks else None
        rec = dict(kind="fk", impl="jax", platform=platform, device=str(dev), batch=n)
        for m, fn in fks.items():
            if m in SLOW_COMPILE and n != max(sizes):
                continue
            if time.time() - T0 > budget:
                rec[f"{m}_skipped"] = "time budget"
                continue
            try:
                tc = time.perf_counter()
                jax.block_until_ready(fn(hand, q))
                rec[f"{m}_first_call_s"] = round(time.perf_counter() - tc, 2)
                t = timeit(lambda: box.__setitem__("x", fn(hand, q)), lambda: jax.block_until_ready(box["x"]))
                rec[f"{m}_hands_per_s"] = n / t
                if ref is not None:
                    rec[f"{m}_max_abs_diff_vs_staged"] = float(maxdiff(box["x"], ref))
            except Exception as e:      # a method that fails on this backend is reported, not fatal
                rec[f"{m}_error"] = f"{type(e).__name__}: {str(e)[:300]}"
            box.clear()
        tt = timeit(lambda: box.__setitem__("y", tips(hand, q)), lambda: jax.block_until_ready(box["y"]))
        rec["fingertips_only_hands_per_s"] = n / tt
        if "auto_hands_per_s" in rec:
            rec["hands_per_s"] = rec["auto_hands_per_s"]
            rec["gbytes_per_s_written"] = n * 21 * 16 * 4 * rec["hands_per_s"] / n / 1e9
        emit(**rec)
        del q, box, ref
    for n in ik_sizes:
        if time.time() - T0 > budget:
            emit(kind="skipped", what="jax ik", platform=platform, batch=n, reason="time budget")
            continue
        q = rand_q(lo, hi, n, rng)
        targets = jax.device_put(tips(hand, jax.device_put(jnp.asarray(q), dev)), dev)
        key = jax.device_put(jax.random.key(0), dev)
        tc = time.perf_counter()
        res = solve(hand, targets, key)
        jax.block_until_ready(res.q)
        compile_s = time.perf_counter() - tc
        box = {}
        t = timeit(lambda: box.__setitem__("r", solve(hand, targets, key)),
                   lambda: jax.block_until_ready(box["r"].q), reps=3)
        res = box["r"]
        qn = np.asarray(res.q)
        within = bool(np.all(qn >= lo) and np.all(qn <= hi))
        emit(kind="ik", impl="jax", platform=platform, device=str(dev), batch=n, seconds=t,
             solves_per_s=n / t, success_rate=float(np.mean(np.asarray(res.success))),
             median_error_m=float(np.median(np.asarray(res.error))), max_error_m=float(np.max(np.asarray(res.error))),
             mean_iterations=float(np.mean(np.asarray(res.iterations))), limits_respected=within,
             any_nan=bool(np.isnan(qn).any()), first_call_s=round(compile_s, 2), num_seeds=8, max_iters=30,
             tol_m=1e-3)
        del targets, res, box


def bench_fk_variants(sizes, budget, rounds=1):
    """Pallas kernel configurations (hands per program, warps) on the GPU, each checked against staged.
    ``rounds`` > 1 times every configuration again in that many interleaved rounds (clock drift and
    run-to-run spread then fall on all of them alike); each round is one record."""
    import jax
    import jax.numpy as jnp
    from jaxhand.hand import paper_hand, _fk_frames_pallas

    dev = jax.devices("gpu")[0]
    hand = jax.device_put(paper_hand("right"), dev)
    lo, hi = np.asarray(hand.lower, np.float64), np.asarray(hand.upper, np.float64)
    rng = np.random.default_rng(2)
    configs = [(128, 4), (64, 4), (64, 2), (32, 2), (128, 2), (256, 4), (32, 1), (64, 1)]
    staged = jax.jit(lambda h, q: h.fk(q, method="staged").frames)
    maxdiff = jax.jit(lambda a, b: jnp.max(jnp.abs(a - b)))
    fns = {c: jax.jit(lambda h, x, b=c[0], w=c[1]: _fk_frames_pallas(h, x, block=b, num_warps=w)) for c in configs}
    for n in sizes:
        q = jax.device_put(jnp.asarray(rand_q(lo, hi, n, rng, wrist=None)), dev)
        ref = jax.block_until_ready(staged(hand, q))
        for r in range(int(rounds)):
            for (block, warps), fn in fns.items():
                if time.time() - T0 > budget:
                    emit(kind="skipped", what="fk variant", batch=n, round=r, reason="time budget")
                    break
                rec = dict(kind="fk_variant", batch=n, block=block, num_warps=warps, round=r)
                try:
                    tc = time.perf_counter()
                    out = jax.block_until_ready(fn(hand, q))
                    rec["first_call_s"] = round(time.perf_counter() - tc, 2)
                    rec["max_abs_diff_vs_staged"] = float(maxdiff(out, ref))
                    del out
                    box = {}
                    t = timeit(lambda: box.__setitem__("x", fn(hand, q)), lambda: jax.block_until_ready(box["x"]),
                               reps=10)
                    rec.update(hands_per_s=n / t, tbytes_per_s_written=n * 1344 / t / 1e12)
                    box.clear()
                except Exception as e:
                    rec["error"] = f"{type(e).__name__}: {str(e)[:400]}"
                emit(**rec)
        del q, ref


def bench_pk(device_name, sizes, ik_sizes, budget):
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        # pytorch_kinematics.ik imports pyplot only for its debug plots; a stub keeps the import working.
        mpl = types.ModuleType("matplotlib")
        mpl.pyplot = types.ModuleType("matplotlib.pyplot")
        mpl.cm = types.ModuleType("matplotlib.cm")
        sys.modules.update({"matplotlib": mpl, "matplotlib.pyplot": mpl.pyplot, "matplotlib.cm": mpl.cm})
    import torch
    import pytorch_kinematics as pk
    from jaxhand.hand import paper_hand
    from jaxhand.urdf import hand_urdf

    hand = paper_hand("right")
    urdf = hand_urdf(hand)
    dev = torch.device(device_name)
    chain_cpu = pk.build_chain_from_urdf(urdf.encode()).to(dtype=torch.float32)
    chain = pk.build_chain_from_urdf(urdf.encode()).to(dtype=torch.float32, device=dev)
    names = chain.get_joint_parameter_names()
    perm = [hand.joint_names.index(nm) for nm in names]
    lo, hi = np.asarray(hand.lower, np.float64), np.asarray(hand.upper, np.float64)
    rng = np.random.default_rng(1)
    sync = (lambda: torch.cuda.synchronize()) if dev.type == "cuda" else (lambda: None)
    # Correctness cross-check: pk's fingertips equal ours.
    q = rand_q(lo, hi, 64, rng, wrist=None)
    with torch.no_grad():
        fr = chain.forward_kinematics(torch.tensor(q[:, perm], device=dev))
    ours = np.asarray(hand.fingertips(q))
    theirs = np.stack([fr[f"{f}_tip"].get_matrix()[:, :3, 3].cpu().numpy() for f in hand.finger_names], 1)
    emit(kind="check", impl="pytorch_kinematics", device=device_name, max_fingertip_diff_m=float(np.abs(ours - theirs).max()))
    for n in sizes:
        if time.time() - T0 > budget:
            emit(kind="skipped", what="pk fk", device=device_name, batch=n, reason="time budget")
            continue
        th = torch.tensor(rand_q(lo, hi, n, rng, wrist=None)[:, perm], device=dev)
        box = {}

        def run():
            with torch.no_grad():
                box["f"] = chain.forward_kinematics(th)
        try:
            t = timeit(run, sync, reps=3)
            emit(kind="fk", impl="pytorch_kinematics", device=device_name, batch=n, seconds=t, hands_per_s=n / t,
                 links=len(box["f"]))
        except RuntimeError as e:       # out of memory at 1M on small cards
            emit(kind="fk", impl="pytorch_kinematics", device=device_name, batch=n, error=str(e)[:200])
        box.clear()
        del th
        if dev.type == "cuda":
            torch.cuda.empty_cache()
    warmed = False
    for n in ik_sizes:
        if time.time() - T0 > budget:
            emit(kind="skipped", what="pk ik", device=device_name, batch=n, reason="time budget")
            continue
        if not warmed:      # CUDA context / cuBLAS / allocator warm-up, not timed
            serial = pk.SerialChain(chain_cpu, "index_tip", "palm").to(dtype=torch.float32, device=dev)
            jl = torch.tensor(np.stack(serial.get_joint_limits(), 1), device=dev, dtype=torch.float32)
            with torch.no_grad():
                g = serial.forward_kinematics(torch.tensor(rand_q(lo, hi, 64, rng)[:, 5:9], device=dev))
            pk.PseudoInverseIK(serial, max_iterations=30, num_retries=10, joint_limits=jl, pos_tolerance=1e-3,
                               rot_tolerance=1e3, early_stopping_any_converged=True, regularlization=1e-6).solve(g)
            sync()
            warmed = True
        total_t, succ, iters = 0.0, [], []
        for f, fname in enumerate(hand.finger_names):
            serial = pk.SerialChain(chain_cpu, f"{fname}_tip", "palm").to(dtype=torch.float32, device=dev)
            jl = torch.tensor(np.stack(serial.get_joint_limits(), 1), device=dev, dtype=torch.float32)
            qf = rand_q(lo, hi, n, rng)[:, 1 + 4 * f: 5 + 4 * f]
            with torch.no_grad():
                goal = serial.forward_kinematics(torch.tensor(qf, device=dev))
            solver = pk.PseudoInverseIK(serial, max_iterations=30, num_retries=10, joint_limits=jl,
                                        pos_tolerance=1e-3, rot_tolerance=1e3, early_stopping_any_converged=True,
                                        early_stopping_no_improvement="all", regularlization=1e-6)
            sync()
            t = time.perf_counter()
            sol = solver.solve(goal)
            sync()
            total_t += time.perf_counter() - t
            # Best retry's position error (a converged retry if any).
            err = sol.err_pos.min(dim=1).values.cpu().numpy()
            succ.append(err < 1e-3)
            iters.append(int(sol.iterations))
        s = np.stack(succ, 1)
        emit(kind="ik", impl="pytorch_kinematics", device=device_name, batch=n, seconds_all_5_fingers=total_t,
             finger_solves_per_s=5 * n / total_t, hand_solves_per_s=n / total_t,
             finger_success_rate=float(s.mean()), hand_success_rate=float(s.all(1).mean()), iterations=iters,
             retries=10, max_iterations=30, pos_tol_m=1e-3)


def main():
    ap = common.parser(__doc__)
    ap.add_argument("--quick", action="store_true", help="tiny sizes (CPU smoke test)")
    ap.add_argument("--budget-s", type=float, default=250.0)
    ap.add_argument("--skip-pk", action="store_true")
    ap.add_argument("--skip-jax-gpu", action="store_true", help="reuse JAX GPU numbers of an earlier run")
    ap.add_argument("--skip-pk-gpu-fk", action="store_true")
    ap.add_argument("--fk-variants", action="store_true", help="also sweep the Pallas kernel's configurations")
    ap.add_argument("--fk-variants-only", action="store_true",
                    help="only the kernel sweep (GPU), at --gpu-sizes, --variant-rounds times")
    ap.add_argument("--variant-rounds", type=int, default=1)
    ap.add_argument("--skip-cpu", action="store_true")
    ap.add_argument("--gpu-sizes", type=str, default=None, help="comma-separated FK batch sizes on the GPU")
    ap.add_argument("--gpu-ik-sizes", type=str, default=None)
    ap.add_argument("--pk-ik-sizes", type=str, default=None)
    ap.add_argument("--fk-methods", type=str, default=",".join(FK_GPU_METHODS))
    args = ap.parse_args()
    import jax
    gpu = [d for d in jax.devices() if d.platform == "gpu"]
    emit(kind="env", **common.hardware(), devices=[str(d) for d in jax.devices()])
    if args.quick:
        cpu_sizes, cpu_ik, gpu_sizes, gpu_ik, pk_ik = [1000], [256], [1000], [1000], [256]
    else:
        cpu_sizes, cpu_ik = [1000, 65536], [1000, 65536]
        gpu_sizes, gpu_ik, pk_ik = [1000, 65536, 1 << 20], [1000, 65536, 1 << 20], [1000, 65536]
    ints = lambda x: [int(v) for v in x.split(",") if v]
    if args.gpu_sizes is not None:
        gpu_sizes = ints(args.gpu_sizes)
    if args.gpu_ik_sizes is not None:
        gpu_ik = ints(args.gpu_ik_sizes)
    if args.pk_ik_sizes is not None:
        pk_ik = ints(args.pk_ik_sizes)
    if args.fk_variants_only:
        if not gpu:
            raise SystemExit("--fk-variants-only needs a GPU")
        bench_fk_variants(gpu_sizes, args.budget_s, args.variant_rounds)
        args.skip_jax_gpu = args.skip_pk = args.skip_cpu = True
        gpu = []
    if gpu:
        if args.fk_variants:
            bench_fk_variants(gpu_sizes[-1:], args.budget_s * 0.25, args.variant_rounds)
        if not args.skip_jax_gpu:
            bench_jax("gpu", gpu_sizes, gpu_ik, args.budget_s * 0.5, tuple(args.fk_methods.split(",")))
        if not args.skip_pk:
            bench_pk("cuda", [] if args.skip_pk_gpu_fk else gpu_sizes, pk_ik, args.budget_s * 0.72)
    if not args.skip_cpu:
        bench_jax("cpu", cpu_sizes, cpu_ik, args.budget_s * 0.87, FK_CPU_METHODS)
    if not args.skip_pk and not args.skip_cpu:
        bench_pk("cpu", cpu_sizes[:1] + ([16384] if not args.quick else []), [1000] if not args.quick else [64],
                 args.budget_s)
    # Ratios on the same device.
    by = {}
    for r in RESULTS:
        if r.get("kind") in ("fk", "ik") and "batch" in r:
            dev = "gpu" if r.get("platform") == "gpu" or r.get("device") == "cuda" else "cpu"
            by[(r["kind"], r["impl"], dev, r["batch"])] = r
    for (kind, impl, dev, n), r in list(by.items()):
        if impl != "jax":
            continue
        ref = by.get((kind, "pytorch_kinematics", dev, n))
        if ref is None:
            continue
        if kind == "fk" and "hands_per_s" in ref:
            emit(kind="ratio", what="fk", device=dev, batch=n, ours_over_pk=r["hands_per_s"] / ref["hands_per_s"])
        if kind == "ik":
            emit(kind="ratio", what="ik five-fingertip solves/s", device=dev, batch=n,
                 ours_over_pk=r["solves_per_s"] / ref["hand_solves_per_s"])
    emit(kind="done", total_s=round(time.time() - T0, 1))


if __name__ == "__main__":
    main()
