"""Evaluates the whole pipeline on seeded scenes never used in training.

For scene i (``jaxhand.world.scene.sample_scene(np.random.default_rng([SEED, i]))``, seed 777 by default; the
shipped detector was trained on seed 2026) the shipped detector and then the pipeline run for one target class,
the chosen grasp executed on the true object; ``jaxhand.app.evaluation`` documents the runs and the measures.

Reported (``OUT/pipeline.md`` and ``OUT/pipeline.json``; the record of every run: experiments/results/pipeline/):
detection AP50 of the target classes, 3D localization error (median, 95th percentile), IK success, executed-grasp
success per class. Every frame passes through the sensor model ``--sensor`` (``jaxhand.world.sensor``; kinect_v2 by
default, ideal = the perfect render of the results before issue 32); the report names it.

usage: python experiments/pipeline/pipeline_eval.py [--scenes 100] [--seed 777] [--sensor kinect_v2] [--physics c] [--hypotheses 6]
       [--rollouts 256] [--refine 8] [--set FIELD=VALUE ...] [--only 3,5,17] [--out out/pipeline_eval]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402

from jaxhand.app import cli, evaluation  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    ap = common.parser(__doc__)
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=777)
    cli.add_validation_options(ap, physics="c", candidates=64, hypotheses=6)
    cli.add_sensor_option(ap, "kinect_v2")  # ideal: the perfect render, as every result before issue 32
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--rollouts", type=int, default=256, help="at most this many candidates x hypotheses per validation")
    ap.add_argument("--squeeze", type=float, default=None,
                    help="grasp.GraspConfig.squeeze and bottle_squeeze (metres the closing targets lie inside the "
                         "surface) for every class; an A/B knob")
    ap.add_argument("--obstacle-margin", type=float, default=None,
                    help="pipeline.PipelineConfig.obstacle_margin (metres the perceived neighbours grow by in the "
                         "validation); an A/B knob, default the pipeline's")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a pipeline.PipelineConfig field, or a grasp.GraspConfig one as grasp.FIELD "
                         "(e.g. --set obstacle_margin=0 --set grasp.rim_pinch=\"('bowl','cup')\"); values are "
                         "Python literals; repeatable: the generic A/B knob")
    ap.add_argument("--only", default=None,
                    help="comma-separated scene indices to run (quick loops on chosen scenes; the report then "
                         "covers those scenes only)")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[2] / "out" / "pipeline_eval"))
    ap.add_argument("--from-partial", default=None,
                    help="write the report from a pipeline_partial.json of an interrupted run (its scenes only)")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    from jaxhand import pipeline
    from jaxhand.app import demo

    args = parse_args(argv)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    if args.from_partial:
        st = json.loads(Path(args.from_partial).read_text())
        args.scenes = st["scenes_done"]
        args.sensor = st.get("sensor", "ideal")
    else:
        cfg = pipeline.default_config(physics=args.physics, frames=0, max_candidates=args.candidates,
                                      hypotheses=args.hypotheses, max_rollouts=args.rollouts, refine=args.refine)
        # --obstacle-margin and --squeeze (quoted by earlier results) are shorthands for --set
        shorthand = ([] if args.obstacle_margin is None else [f"obstacle_margin={args.obstacle_margin!r}"]) + (
            [] if args.squeeze is None else [f"grasp.squeeze={args.squeeze!r}", f"grasp.bottle_squeeze={args.squeeze!r}"])
        cfg = evaluation.apply_overrides(cfg, shorthand + args.set)
        scene_ids = range(args.scenes) if args.only is None else [int(v) for v in args.only.split(",") if v.strip()]
        st = evaluation.evaluate(args.seed, scene_ids, demo._detector(args.checkpoint), cfg, out_dir,
                                 sensor=args.sensor)
    evaluation.write_report(args, st["images"], st["anns"], st["results"], st["loc_err"], st["runs"], st["wall_s"],
                            out_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
