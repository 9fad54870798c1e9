"""``python -m jaxhand`` / ``jaxhand``: command line of the hand and simulation package.

Subcommands live in :data:`COMMANDS` (name -> (add_arguments, run, help)), added with :func:`register`, so
further ones (``demo``, ``grasp``) are one function pair each. Heavy imports happen inside ``run``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Callable

COMMANDS: dict[str, tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int], str]] = {}


def register(name: str, help: str, add_arguments: Callable[[argparse.ArgumentParser], None],
             run: Callable[[argparse.Namespace], int]) -> None:
    """Adds subcommand ``name``: ``add_arguments(parser)`` declares its flags, ``run(args)`` returns the
    exit code. Raises ValueError if the name is taken."""
    if name in COMMANDS:
        raise ValueError(f"subcommand {name!r} is already registered")
    COMMANDS[name] = (add_arguments, run, help)


def _render_dataset_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--n", type=int, required=True, help="number of images")
    p.add_argument("--seed", type=int, default=0, help="base seed (scene i uses (seed, i))")
    p.add_argument("--height", type=int, default=424, help="image height in pixels (Kinect v2 depth: 424)")
    p.add_argument("--width", type=int, default=512, help="image width in pixels (Kinect v2 depth: 512)")
    p.add_argument("--workers", type=int, default=max(1, min(4, os.cpu_count() or 1)),
                   help="rendering processes")
    p.add_argument("--splits", type=float, nargs=3, default=(0.8, 0.1, 0.1), metavar=("TRAIN", "VAL", "TEST"),
                   help="split fractions")
    p.add_argument("--min-area", type=int, default=30, help="fewest visible pixels to annotate an object")
    p.add_argument("--depth-format", choices=("png16", "npy"), default="png16",
                   help="png16: uint16 millimetres; npy: float32 metres")
    p.add_argument("--objects", type=int, nargs=2, default=None, metavar=("MIN", "MAX"),
                   help="objects per scene (default 2 6)")
    p.add_argument("--no-shadows", action="store_true", help="render without shadows (faster)")
    from jaxhand.world.scene import WORLDS

    p.add_argument("--world", choices=sorted(WORLDS), default="default",
                   help="scene preset (jaxhand.world.scene.WORLDS). default: the world of tabletop-v1. randomized: "
                        "varies what a detector must not rely on: tables and objects of any colour a third of the "
                        "time, textured and coloured floors and walls, 1-4 lights of 2700-9000 K over wider "
                        "positions and intensities, 0-5 distractor shapes of no class (labelled background) on the "
                        "table; its ranges: jaxhand.world.randomization.RANDOMIZED, README's table, meta.json "
                        "(default: %(default)s)")
    add_sensor_option(p, "kinect_v2")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_validation_options(p: argparse.ArgumentParser, *, physics: str = "mjx", candidates: int = 32,
                           hypotheses: int | None = None) -> None:
    """``--physics``, ``--candidates``, ``--hypotheses`` and ``--refine``: how a pipeline run validates its grasp
    candidates (``pipeline.default_config``'s arguments), shared by ``demo`` / ``grasp`` and
    ``experiments/pipeline/pipeline_eval.py``, which differ only in the defaults given here."""
    p.add_argument("--physics", choices=("mjx", "c", "warp"), default=physics,
                   help="validation engine: MJX (batched on the accelerator), MuJoCo C (mujoco.rollout) or MJX on "
                        "MuJoCo Warp (pip install -e '.[warp]'; fast on an NVIDIA GPU); default %(default)s")
    p.add_argument("--candidates", type=int, default=candidates,
                   help="grasp candidates validated at once (default %(default)s)")
    p.add_argument("--hypotheses", type=int, default=hypotheses,
                   help="object hypotheses every candidate is validated on (1: the perceived object only; "
                        + ("default: 6 with --physics c, 1 with mjx)" if hypotheses is None else "default %(default)s)"))
    p.add_argument("--refine", type=int, default=None,
                   help="best candidates validated again on 24 fresh hypotheses before the choice (default: 8 "
                        "with --physics c and more than one hypothesis, else 0)")


def add_sensor_option(p: argparse.ArgumentParser, default: str) -> None:
    """``--sensor``: the sensor model frames pass through (``jaxhand.world.sensor`` presets)."""
    from jaxhand.world.sensor import PRESETS

    p.add_argument("--sensor", choices=sorted(PRESETS), default=default,
                   help="sensor model the rendered frames pass through (ideal: the perfect render; kinect_v2: "
                        "noise, dropouts, flying pixels, misregistration; default %(default)s)")


def _render_dataset_run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import dataclasses

    from jaxhand.perception import dataset
    from jaxhand.world import scene

    sc = scene.world_config(args.world)
    if args.objects is not None:
        sc = dataclasses.replace(sc, num_objects=tuple(args.objects))
    if args.no_shadows:
        sc = dataclasses.replace(sc, shadows=False)
    cfg = dataset.DatasetConfig(n=args.n, seed=args.seed, height=args.height, width=args.width,
                                split_fractions=tuple(args.splits), min_area=args.min_area,
                                depth_format=args.depth_format, scene=sc, sensor=args.sensor)
    summary = dataset.render_dataset(args.out, cfg, workers=args.workers, progress=not args.quiet)
    print(json.dumps(summary))
    return 0


register("render-dataset", "render a synthetic tabletop detection dataset (COCO annotations, depth, cameras)",
         _render_dataset_args, _render_dataset_run)


def _pipeline_args(p: argparse.ArgumentParser, target_default) -> None:
    from jaxhand.world.objects import CLASSES

    p.add_argument("--out", default="out", help="output directory (pictures, report.json, report.md)")
    p.add_argument("--checkpoint", default=None, help="detector directory (default: the shipped detector)")
    p.add_argument("--target", default=target_default, choices=CLASSES,
                   help="class to grasp (default: %(default)s; none = best-scoring graspable detection)")
    add_validation_options(p)
    p.add_argument("--seeds", type=int, default=8, help="IK seeds per grasp placement")
    p.add_argument("--hand", choices=("auto", "right", "left", "both"), default="auto",
                   help="which hand grasps (auto: the right, else the left when the right cannot, else both at "
                        "once for a cube; both: only two-hand clamps, as the seed's Figure 9 b)")
    p.add_argument("--score-threshold", type=float, default=0.3, help="ignore detections below this score")
    p.add_argument("--frames", type=int, default=6, help="frames of the executed grasp to render (0: none)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the IK seeds")
    p.add_argument("--quiet", action="store_true", help="no stage progress")


def _pipeline_config(args: argparse.Namespace):
    import dataclasses

    from jaxhand.planning import grasp
    from jaxhand import pipeline

    cfg = pipeline.default_config(
        target=args.target, physics=args.physics, max_candidates=args.candidates, side=args.hand,
        score_threshold=args.score_threshold, frames=args.frames, seed=args.seed, hypotheses=args.hypotheses,
        refine=args.refine, grasp=dataclasses.replace(grasp.default_config(), ik_seeds=args.seeds))
    if args.quiet and cfg.physics == "warp":
        _quiet_warp()
    return cfg


def _quiet_warp() -> None:
    """NVIDIA Warp's info lines off (its start-up banner and one line per kernel module it loads): ``--quiet``
    with ``--physics warp``; its warnings stay."""
    import warp

    warp.config.log_level = warp.LOG_WARNING


def _demo_run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from jaxhand.app import demo

    rep = demo.run_demo(args.out, checkpoint=args.checkpoint, config=_pipeline_config(args), quiet=args.quiet,
                        sensor=args.sensor)
    return 0 if rep["status"] == "ok" else 1


def _grasp_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rgb", required=True, help="colour image (PNG/JPEG)")
    p.add_argument("--depth", required=True, help="registered depth: .npy float metres or 16-bit PNG millimetres")
    p.add_argument("--camera", required=True, help="camera JSON: intrinsics, T_world_cam (OpenCV axes), table_z")
    _pipeline_args(p, None)


def _grasp_run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from jaxhand.app import demo

    rep = demo.run_on_files(args.rgb, args.depth, args.camera, args.out, checkpoint=args.checkpoint,
                            config=_pipeline_config(args), quiet=args.quiet)
    if rep["status"] != "ok":
        print(f"{rep['status']}: {rep['message']}", file=sys.stderr)
    return 0 if rep["status"] == "ok" else 1


register("demo", "the whole pipeline on the embedded default scene with the shipped detector (writes out/)",
         lambda p: (_pipeline_args(p, "cube"), add_sensor_option(p, "ideal")), _demo_run)
register("grasp", "detect, localize, plan and validate a grasp on your own RGB-D frame",
         _grasp_args, _grasp_run)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxhand", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (add_args, _, help_) in COMMANDS.items():
        add_args(sub.add_parser(name, help=help_, description=help_))
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parses ``argv`` (``sys.argv[1:]`` if None), runs the subcommand, returns its exit code. Bad
    arguments exit with code 2 (argparse); a ValueError from the command prints ``error: ...`` and
    returns 2."""
    args = build_parser().parse_args(argv)
    _, run, _ = COMMANDS[args.command]
    try:
        return int(run(args) or 0)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
