"""Why did an executed grasp fail? Re-runs chosen scenes of ``pipeline_eval.py`` and executes the chosen grasp
again on variants of the object that mix perceived and true properties (MuJoCo C, one rollout each).

    python experiments/pipeline/diagnose_runs.py --seed 777 --only 11,40,52 [--out DIR]

Per scene it prints (and writes ``diagnosis.json``): the target's localization error (position, yaw, sizes),
then the chosen candidate's verdict (lift, displacement, penetration, success) on
  truth            the true object at its true pose among the true neighbours (what the evaluation executed);
  truth alone      the same without neighbours;
  truth @ percept  the true object (geometry, mass, friction) at the perceived position and yaw, true neighbours;
  geom @ truth     the perceived geometry with the true mass and friction at the true pose, true neighbours;
  physics @ percept the perceived geometry and pose with the true mass and friction, true neighbours;
  percept          the perceived object at the perceived pose among the true neighbours.
A variant that flips the verdict against ``truth`` names what the validation got wrong: the pose, the
geometry, the mass and friction, or the neighbours. ``--sweep N`` also runs the chosen grasp on N poses of the
true object around its true pose (the hypotheses' spread: +-3 mm, a cube's yaw +-0.05 rad, a round object's
yaw over one side of its collision polygon), true neighbours, and prints the share that held: how fragile the
grasp is to what perception cannot pin down. ``--attribute`` also executes the truth with one property at a time
set to its perceived value (each size parameter, the mass, the sliding and torsional friction): a property whose
perceived value turns a failure into a hold is one the validation's model got wrong in a way that mattered.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402

from jaxhand import pipeline  # noqa: E402
from jaxhand import sim as _sim  # noqa: E402
from jaxhand.app import demo  # noqa: E402
from jaxhand.app.evaluation import apply_overrides, scene_and_target, truth_for  # noqa: E402
from jaxhand.pipeline import stages  # noqa: E402
from jaxhand.world import objects as _obj  # noqa: E402


def _yaw_err(kind, a, b):
    period = np.pi / 2 if kind == "cube" else 2 * np.pi
    d = (a - b + period / 2) % period - period / 2
    return float(d)


def diagnose(seed: int, i: int, det, cfg0, sweep: int = 0, attribute: bool = False) -> dict:
    s, f, target = scene_and_target(seed, i)
    if target is None:
        return {"scene": i, "target": None, "status": "no target class in the scene"}
    seen = {}
    cfg = dataclasses.replace(cfg0, target=target, seed=i)
    r = pipeline.run(f.rgb, f.depth, f.intrinsics, f.T_world_cam, det, cfg, table_z=s.table_z,
                     ground_truth=truth_for(s.objects, seen))
    out = {"scene": i, "target": target, "status": r.status, "success": bool(r.success)}
    if r.grasp is None or "lo" not in seen:
        return out
    lo, o, others = seen["lo"], seen["obj"], seen["others"]
    g = r.grasp
    out.update(chosen=f"{g['approach']} {g['preshape']}", hypotheses_held=g["hypotheses_held"],
               pos_err_mm=(1000 * (lo.position - np.asarray(o.pos))).round(1).tolist(),
               yaw_err=round(_yaw_err(lo.kind, lo.yaw, o.yaw), 3),
               perceived_size={k: round(v, 4) for k, v in lo.spec.params.items()},
               true_size={k: round(v, 4) for k, v in o.spec.params.items()},
               true_mass=o.spec.mass, true_friction=list(o.spec.friction),
               perceived_mass=lo.spec.mass, perceived_friction=list(lo.spec.friction))
    c1 = pipeline.grasp_candidates(g)
    hand = stages.hands_for(g["hand"])
    vcfg = dataclasses.replace(cfg.validation, table_z=s.table_z)
    quat = lambda yaw: _obj.yaw_quat(yaw)
    obs_true = [(sp, p, quat(y)) for sp, p, y in others]
    phys = dict(mass=o.spec.mass, friction=o.spec.friction)
    variants = {
        "truth": (o.spec, o.pos, o.yaw, obs_true),
        "truth alone": (o.spec, o.pos, o.yaw, []),
        "truth @ percept": (o.spec, lo.position, lo.yaw, obs_true),
        "geom @ truth": (dataclasses.replace(lo.spec, **phys), o.pos, o.yaw, obs_true),
        "physics @ percept": (dataclasses.replace(lo.spec, **phys), lo.position, lo.yaw, obs_true),
        "percept": (lo.spec, lo.position, lo.yaw, obs_true),
    }
    if attribute:
        for j, name in enumerate(_obj.SIZE_FIELDS[o.spec.kind]):
            size = list(o.spec.size)
            size[j] = lo.spec.size[j]
            try:
                spec_j = dataclasses.replace(o.spec, size=tuple(size))
            except ValueError:  # e.g. a perceived neck wider than the true body: not a valid object
                continue
            pos_j = np.asarray(o.pos, np.float64).copy()
            pos_j[2] = _obj.object_rest_z(spec_j, s.table_z)  # a changed height still rests on the table
            variants[f"truth, perceived {name}"] = (spec_j, pos_j, o.yaw, obs_true)
        variants["truth, perceived mass"] = (dataclasses.replace(o.spec, mass=lo.spec.mass), o.pos, o.yaw, obs_true)
        for j, name in ((0, "sliding friction"), (1, "torsional friction")):
            fr = list(o.spec.friction)
            fr[j] = lo.spec.friction[j]
            variants[f"truth, perceived {name}"] = (dataclasses.replace(o.spec, friction=tuple(fr)), o.pos, o.yaw,
                                                   obs_true)
    res = {}
    for name, (spec, pos, yaw, obs) in variants.items():
        v = pipeline.execute_grasp(hand, spec, np.asarray(pos, np.float64), float(yaw), c1, vcfg, frames=0,
                                   obstacles=obs)["verdict"]
        res[name] = {k: (round(float(v[k]), 4) if not isinstance(v[k], bool) else v[k])
                     for k in ("success", "lift", "displacement", "max_penetration") if k in v}
    out["variants"] = res
    if sweep > 0:
        rng = np.random.default_rng([seed, i, 99])
        hyps = []
        for _ in range(sweep):
            p = np.asarray(o.pos, np.float64).copy()
            p[:2] += rng.uniform(-0.003, 0.003, 2)
            side = 2 * math.pi / _obj.hull_sides(o.spec.kind)
            dy = rng.uniform(-0.05, 0.05) if o.spec.kind == "cube" else rng.uniform(0, side)
            hyps.append((o.spec, p, quat(float(o.yaw) + dy)))
        rv = _sim.RobustValidator(hand, hyps, vcfg, obstacles=obs_true)
        held = np.asarray(rv.validate_c(c1).success)[:, 0]
        out["sweep_held"] = float(held.mean())
    out["execution"] = {k: r.execution[k] for k in ("success", "lift", "displacement") if k in r.execution}
    return out


def main(argv=None) -> int:
    ap = common.parser(__doc__)
    ap.add_argument("--seed", type=int, default=777)
    ap.add_argument("--only", required=True, help="comma-separated scene indices")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--candidates", type=int, default=64)
    ap.add_argument("--hypotheses", type=int, default=6)
    ap.add_argument("--rollouts", type=int, default=256)
    ap.add_argument("--sweep", type=int, default=0, help="poses of the true object to run the chosen grasp on")
    ap.add_argument("--attribute", action="store_true",
                    help="also execute the truth with each property set to its perceived value, one at a time")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="PipelineConfig overrides, as pipeline_eval.py's --set (e.g. side=both)")
    ap.add_argument("--out", default=None, help="folder for diagnosis.json (default: print only)")
    args = ap.parse_args(argv)
    det = demo._detector(args.checkpoint)
    # pipeline_eval.py's settings, so the same grasp is chosen
    cfg0 = apply_overrides(pipeline.default_config(physics="c", frames=0, max_candidates=args.candidates,
                                                   hypotheses=args.hypotheses, max_rollouts=args.rollouts), args.set)
    rows = []
    for i in [int(v) for v in args.only.split(",") if v.strip()]:
        d = diagnose(args.seed, i, det, cfg0, args.sweep, args.attribute)
        rows.append(d)
        print(json.dumps(d), flush=True)
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "diagnosis.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
