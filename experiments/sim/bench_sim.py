"""Grasp validations per second: MJX (jit(vmap(scan(mjx.step))) on the default JAX device; its JAX backend, and
with ``--engines mjx,warp`` also MuJoCo Warp's) vs MuJoCo's C engine (mujoco.rollout on all CPU cores), same
candidates, same model, same 300 steps, with verdict agreement (each MJX backend against C, and Warp against
MJX's JAX backend).

Candidates: the planner's (jaxhand.grasp) top and side grasps of a 5 cm, 100 g cube (and optionally a cup), or
with ``--hands 2`` the feasible two-palm clamps of the cube (jaxhand.bimanual; both hands in one model), tiled
to the batch size and jittered (wrist position sigma 1 cm, yaw sigma 0.15 rad, closing targets sigma
0.1 rad; fixed seed) so the batch holds both successes and failures near the decision boundary.

Prints one JSON line per (object, config, batch size) and a final summary line; --out writes them as JSON.

  python experiments/sim/bench_sim.py                   # sizes 1024 4096 16384, configs default
  python experiments/sim/bench_sim.py --configs default,fast --sizes 4096,16384
  python experiments/sim/bench_sim.py --configs 'default,it2:iterations=2;ls_iterations=4' --sizes 4096
  python experiments/sim/bench_sim.py --hands 2        # both hands clamping the cube (jaxhand.bimanual)
  python experiments/sim/bench_sim.py --engines mjx,warp --objects cube,cup --sizes 4096,16384
  JAX_PLATFORMS=cpu python experiments/sim/bench_sim.py --quick # CPU smoke test (tiny batch)
"""
from __future__ import annotations

import dataclasses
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
from jaxhand import bimanual, grasp, objects, sim  # noqa: E402
from jaxhand import hand as H  # noqa: E402
from jaxhand.sim.engines import MJXEngine  # noqa: E402


def jitter(base: sim.GraspCandidates, n: int, seed: int) -> sim.GraspCandidates:
    """``n`` candidates: ``base`` tiled, wrist position / yaw / closing targets perturbed (fixed seed)."""
    rng = np.random.default_rng(seed)
    idx = np.arange(n) % base.batch_size
    dpos = rng.normal(0, 0.01, (n, 3))                   # draws in this order: runs of one seed repeat exactly
    yaw = rng.normal(0, 0.15, n)
    return _perturbed(base[idx], yaw, dpos, rng.normal(0, 0.1, (n, 21)))


def jitter_pair(base: sim.BimanualCandidates, n: int, seed: int) -> sim.BimanualCandidates:
    """Two-hand candidates as :func:`jitter`: both hands turned by the same yaw about the object (the clamp
    stays a clamp), each hand's wrist position and targets perturbed on its own."""
    rng = np.random.default_rng(seed)
    idx = np.arange(n) % base.batch_size
    c = base[idx]
    yaw = rng.normal(0, 0.15, n)
    return sim.BimanualCandidates(*(_perturbed(h, yaw, rng.normal(0, 0.01, (n, 3)), rng.normal(0, 0.1, (n, 21)))
                                    for h in c.hands()))


def _perturbed(c: sim.GraspCandidates, yaw, dpos, dq) -> sim.GraspCandidates:
    """``c`` turned by ``yaw [n]`` about world z through the origin, wrists moved by ``dpos [n, 3]`` (before the
    turn), closing targets by ``dq [n, 21]``."""
    n = c.batch_size
    pos = np.asarray(c.wrist_pos, np.float64) + dpos
    qz = np.stack([np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)], 1)    # about world z
    q = np.asarray(c.wrist_quat, np.float64)
    w1, x1, y1, z1 = qz.T
    w2, x2, y2, z2 = q.T
    quat = np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], 1)
    # the object sits at the origin: rotating the wrist about world z through the object keeps the grasp
    cz, sz = np.cos(yaw), np.sin(yaw)
    pos = np.stack([cz * pos[:, 0] - sz * pos[:, 1], sz * pos[:, 0] + cz * pos[:, 1], pos[:, 2]], 1)
    app = np.asarray(c.approach, np.float64)
    app = np.stack([cz * app[:, 0] - sz * app[:, 1], sz * app[:, 0] + cz * app[:, 1], app[:, 2]], 1)
    qc = np.asarray(c.q_close, np.float64) + dq
    return sim.GraspCandidates(wrist_pos=jnp.asarray(pos, jnp.float32), wrist_quat=jnp.asarray(quat, jnp.float32),
                               approach=jnp.asarray(app, jnp.float32), q_pre=c.q_pre,
                               q_close=jnp.asarray(qc, jnp.float32))


def make_object(kind: str):
    if kind == "cube":
        return objects.ObjectSpec("cube", (0.05,), mass=0.1, friction=(0.8, 0.01, 1e-4))
    return objects.sample_object(kind, np.random.default_rng(0))


def main(argv=None):
    ap = common.parser(__doc__)
    ap.add_argument("--sizes", default="1024,4096,16384")
    ap.add_argument("--configs", default="default",
                    help="comma list of presets (default, fast) or NAME:key=value;key=value variants of default")
    ap.add_argument("--objects", default="cube", help="comma list of object kinds")
    ap.add_argument("--threads", type=int, default=0, help="C engine threads (0: all CPUs)")
    ap.add_argument("--repeat", type=int, default=2, help="timed MJX runs after the compiling one")
    ap.add_argument("--no-c", action="store_true", help="skip the C engine")
    ap.add_argument("--c-max", type=int, default=1 << 30, help="largest batch run on the C engine")
    ap.add_argument("--hands", type=int, choices=(1, 2), default=1,
                    help="2: both hands clamp the cube at once (cube only)")
    ap.add_argument("--engines", default="mjx",
                    help="comma list of MJX backends to time: mjx (JAX), warp (MuJoCo Warp, the warp extra)")
    ap.add_argument("--warp-constraints", type=int, default=None,
                    help="MuJoCo Warp's constraint rows per candidate (MJXEngine.constraints_per_world; default "
                         "its bound from the contacts it allows)")
    ap.add_argument("--quick", action="store_true", help="tiny CPU smoke run")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    sizes = [16] if args.quick else [int(s) for s in args.sizes.split(",")]
    impls = [{"mjx": "jax", "warp": "warp"}[e] for e in args.engines.split(",")]
    threads = args.threads or os.cpu_count() or 1
    env = dict(bench="sim", **common.hardware(), devices=str(jax.devices()), c_threads=threads)
    import mujoco

    env["mujoco"] = mujoco.__version__
    print(json.dumps(env), flush=True)
    rows = [env]
    hand = H.paper_hand()
    presets = {"default": sim.default_config(), "fast": sim.fast_config()}

    def config_of(entry: str):
        """A preset by name, or ``NAME:key=value;...`` overrides of the default (ints, floats, None)."""
        if ":" not in entry:
            return entry, presets[entry]
        name, sets = entry.split(":", 1)
        kw = {}
        for item in filter(None, sets.split(";")):
            k, v = item.split("=", 1)
            kw[k] = None if v == "None" else (int(v) if v.lstrip("-").isdigit() else float(v))
        return name, dataclasses.replace(sim.default_config(), **kw)
    for kind in args.objects.split(","):
        spec = make_object(kind)
        pos = np.array([0.0, 0.0, objects.object_rest_z(spec)])
        t0 = time.perf_counter()
        if args.hands == 2:
            if kind != "cube":
                raise SystemExit("--hands 2 clamps the cube only")
            hands = (H.paper_hand("right"), H.paper_hand("left"))
            plan = bimanual.plan_bimanual(*hands, spec, pos)
            base, shake = plan.candidates[np.flatnonzero(plan.feasible)], jitter_pair
        else:
            hands = hand
            plan = grasp.plan_grasps(hand, spec, pos)
            base, shake = plan.candidates, jitter
        t_plan = time.perf_counter() - t0
        for centry in args.configs.split(","):
            cname, cfg = config_of(centry)
            v = sim.GraspValidator(hands, spec, object_pos=pos, config=cfg)
            if args.warp_constraints is not None:
                v.engines["warp"] = MJXEngine(v.vm, impl="warp", constraints_per_world=args.warp_constraints)
            for n in sizes:
                cands = shake(base, n, seed=n)
                row = dict(object=kind, hands=args.hands, config=cname, batch=n, steps=cfg.total_steps,
                           iterations=cfg.iterations,
                           ls_iterations=cfg.ls_iterations, max_contact_points=cfg.max_contact_points,
                           max_geom_pairs=cfg.max_geom_pairs, plan_s=round(t_plan, 2),
                           planned=plan.candidates.batch_size, feasible=int(plan.feasible.sum()))
                if "warp" in impls:
                    row.update(warp_contacts_per_world=v.engines["warp"].contacts_per_world,
                               warp_constraints_per_world=v.engines["warp"].constraints_per_world)
                mjx_res, mjx_t = {}, {}
                for impl in impls:
                    key = "mjx" if impl == "jax" else "warp"
                    last = {}
                    tm = common.time_calls(lambda: v.run_mjx(cands, impl=impl),
                                           sync=lambda r: last.update(r=common.block(r)), warmup=1,
                                           reps=max(args.repeat, 1))
                    row[f"{key}_compile_and_first_s"] = round(tm.warmup_s, 2)
                    _, res_m = last["r"]
                    t_m = tm.min
                    mjx_res[key], mjx_t[key] = res_m, t_m
                    row.update({f"{key}_s": round(t_m, 4), f"{key}_grasps_per_s": round(n / t_m, 1),
                                f"{key}_env_steps_per_s": round(n * cfg.total_steps / t_m),
                                f"{key}_success": float(np.mean(np.asarray(res_m.success))),
                                f"{key}_unstable": float(np.mean(np.asarray(res_m.unstable)))})
                    print(json.dumps(dict(row, partial=f"{key} so far")), flush=True)
                if "mjx" in mjx_res and "warp" in mjx_res:
                    row["agreement_warp_mjx"] = round(sim.agreement(mjx_res["warp"], mjx_res["mjx"]), 4)
                if not args.no_c and n <= args.c_max:
                    v.warm_c(n)          # compile the C path's JAX helpers outside the timed run
                    res_c = v.validate_c(cands, nthread=threads)
                    tc = v.last_c_timing
                    row.update(c_s=round(tc["total"], 3), c_rollout_s=round(tc["rollout"], 3),
                               c_grasps_per_s=round(n / tc["total"], 1),
                               c_rollout_grasps_per_s=round(n / tc["rollout"], 1),
                               c_env_steps_per_s=round(n * cfg.total_steps / tc["rollout"]),
                               c_success=float(np.mean(np.asarray(res_c.success))))
                    for key, res_m in mjx_res.items():
                        name = "" if key == "mjx" else "_warp"
                        row.update({f"agreement{name}": round(sim.agreement(res_m, res_c), 4),
                                    f"ratio_{key}_over_c": round(tc["total"] / mjx_t[key], 2),
                                    f"ratio_{key}_over_c_rollout_only": round(tc["rollout"] / mjx_t[key], 2)})
                print(json.dumps(row), flush=True)
                rows.append(row)
                if args.out:
                    with open(args.out, "w") as f:
                        json.dump(rows, f, indent=1)
    return rows


if __name__ == "__main__":
    main()
