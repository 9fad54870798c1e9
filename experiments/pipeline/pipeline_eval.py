"""Evaluates the whole pipeline on seeded scenes never used in training (issue 7's "Measure").

For scene i (``jaxhand.scene.sample_scene(np.random.default_rng([SEED, i]))``, seed 777 by default; the shipped
detector was trained on seed 2026) the script renders the RGB-D frame, runs the shipped detector, and then the
pipeline for one target: the scene's classes among cube, cup, bowl, bottle taken in turn (scene i targets the
(i mod 4)-th of them that the scene holds), with the chosen grasp executed on the true object.

Reported (``OUT/pipeline.md`` and ``OUT/pipeline.json``; the record of every run: experiments/results/pipeline/):
  detection AP50 (pycocotools, visible-pixel boxes as ground truth) of the target classes over all scenes;
  3D localization error of every detected target-class object (IoU >= 0.5 with its ground truth, same class):
    median and 95th percentile, millimetres;
  IK success: share of runs with at least one IK-feasible candidate, and share of feasible candidates;
  executed-grasp success per class (a run whose target was not detected, or had no valid grasp, counts as a
    failure of that class).

usage: python experiments/pipeline/pipeline_eval.py [--scenes 100] [--seed 777] [--physics c] [--hypotheses 6]
       [--rollouts 256] [--refine 8] [--set FIELD=VALUE ...] [--only 3,5,17] [--out out/pipeline_eval]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TARGETS = ("cube", "cup", "bowl", "bottle")


def _iou(a, b):
    x0, y0 = np.maximum(a[0], b[0]), np.maximum(a[1], b[1])
    x1, y1 = np.minimum(a[2], b[2]), np.minimum(a[3], b[3])
    inter = max(x1 - x0, 0.0) * max(y1 - y0, 0.0)
    ua = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / ua if ua > 0 else 0.0


def scene_and_target(seed: int, i: int):
    """Scene ``i`` of ``seed``, its rendered frame, and its target class (the (i mod n)-th of the target
    classes it holds; None when it holds none). Shared with ``diagnose_runs.py``, so both see the same runs."""
    from jaxhand import scene as sc

    s = sc.sample_scene(np.random.default_rng([seed, i]))
    f = sc.render(s)
    present = [c for c in TARGETS if any(o.spec.kind == c for o in s.objects)]
    return s, f, (present[i % len(present)] if present else None)


def target_annotations(image_id: int, s, gt_boxes, areas, first_id: int) -> list:
    """COCO ground truth of one scene: the visible boxes (``gt_boxes [n, 4]`` xyxy, ``areas [n]`` pixels, from
    ``scene.visible_boxes``) of its target-class objects with at least 30 pixels, ids from ``first_id``."""
    from jaxhand.objects import CLASSES

    anns = []
    for k, o in enumerate(s.objects):
        if areas[k] >= 30 and o.spec.kind in TARGETS:
            x0, y0, x1, y1 = (float(v) for v in gt_boxes[k])
            anns.append({"id": first_id + len(anns), "image_id": image_id,
                         "category_id": CLASSES.index(o.spec.kind) + 1,
                         "bbox": [x0, y0, x1 - x0, y1 - y0], "area": float(areas[k]), "iscrowd": 0})
    return anns


def target_results(image_id: int, det: dict) -> list:
    """COCO results of one image's detections (``boxes``, ``scores``, ``class_names``) of the target classes."""
    from jaxhand.objects import CLASSES

    return [{"image_id": image_id, "category_id": CLASSES.index(name) + 1,
             "bbox": [float(b[0]), float(b[1]), float(b[2] - b[0]), float(b[3] - b[1])], "score": float(sco)}
            for b, sco, name in zip(det["boxes"], det["scores"], det["class_names"]) if name in TARGETS]


def truth_for(objs, record: dict | None = None):
    """The ``ground_truth`` callable of ``pipeline.run`` for a scene's objects: the true object of the
    localized class nearest the perceived position, with the other objects as its neighbours (None when the
    scene holds no object of that class: a detection relabelled as the target class). ``record`` (a dict), if
    given, receives ``lo``, ``obj`` and ``others`` of the last call."""
    def truth(lo):
        same = [o for o in objs if o.spec.kind == lo.kind]
        if not same:
            return None
        o = min(same, key=lambda o: np.linalg.norm(np.asarray(o.pos) - lo.position))
        others = [(p.spec, np.asarray(p.pos, np.float64), float(p.yaw)) for p in objs if p is not o]
        if record is not None:
            record.update(lo=lo, obj=o, others=others)
        return o.spec, np.asarray(o.pos, np.float64), float(o.yaw), others

    return truth


def apply_overrides(cfg, items):
    """``cfg`` (a PipelineConfig) with ``FIELD=VALUE`` / ``grasp.FIELD=VALUE`` / ``bimanual.FIELD=VALUE``
    overrides applied; a value is a Python literal (a bare word is a string). Unknown fields and values of the
    wrong type raise ValueError."""
    import ast

    for item in items:
        key, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"--set expects FIELD=VALUE, got {item!r}")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        owner, _, name = key.rpartition(".")
        if owner not in ("", "grasp", "bimanual"):
            raise ValueError(f"--set {key}: only PipelineConfig fields and grasp.FIELD / bimanual.FIELD are set")
        target = getattr(cfg, owner) if owner else cfg
        names = {f.name for f in dataclasses.fields(target)}
        if name not in names:
            raise ValueError(f"--set {key}: unknown field; {type(target).__name__} has {sorted(names)}")
        old = getattr(target, name)
        if isinstance(old, tuple) and isinstance(value, list):
            value = tuple(value)
        if old is not None and not (isinstance(value, type(old)) or (isinstance(old, float) and isinstance(value, int))):
            raise ValueError(f"--set {key}={text}: expected a {type(old).__name__} like {old!r}")
        new = dataclasses.replace(target, **{name: value})
        cfg = dataclasses.replace(cfg, **{owner: new}) if owner else new
    return cfg


def main(argv=None) -> int:
    import jax
    from tqdm import tqdm

    from jaxdet.evaluate import coco_metrics
    from jaxhand import demo, localize, pipeline
    from jaxhand import scene as sc

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=777)
    ap.add_argument("--physics", choices=("mjx", "c"), default="c")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--candidates", type=int, default=64)
    ap.add_argument("--hypotheses", type=int, default=6, help="object hypotheses per validation (1: perceived only)")
    ap.add_argument("--rollouts", type=int, default=256, help="at most this many candidates x hypotheses per validation")
    ap.add_argument("--refine", type=int, default=None,
                    help="best candidates validated again on fresh hypotheses (default: the pipeline's, 8 on C)")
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
    args = ap.parse_args(argv)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    if args.from_partial:
        st = json.loads(Path(args.from_partial).read_text())
        args.scenes = st["scenes_done"]
        return _report(args, st["images"], st["anns"], st["results"], st["loc_err"], st["runs"], st["wall_s"], out_dir)

    det = demo._detector(args.checkpoint)
    cfg0 = pipeline.default_config(physics=args.physics, frames=0, max_candidates=args.candidates,
                                   hypotheses=args.hypotheses, max_rollouts=args.rollouts, refine=args.refine)
    # --obstacle-margin and --squeeze (quoted by earlier results) are shorthands for --set
    legacy = ([] if args.obstacle_margin is None else [f"obstacle_margin={args.obstacle_margin!r}"]) + (
        [] if args.squeeze is None else [f"grasp.squeeze={args.squeeze!r}", f"grasp.bottle_squeeze={args.squeeze!r}"])
    cfg0 = apply_overrides(cfg0, legacy + args.set)
    images, anns, results = [], [], []
    loc_err, runs = [], []
    t_start = time.perf_counter()
    scene_ids = range(args.scenes) if args.only is None else [int(v) for v in args.only.split(",") if v.strip()]
    for n_done, i in enumerate(tqdm(scene_ids, desc="scenes")):
        s, f, target = scene_and_target(args.seed, i)
        gt_boxes, areas = sc.visible_boxes(f.segmentation, len(s.objects), min_area=30)
        images.append({"id": i + 1, "width": f.rgb.shape[1], "height": f.rgb.shape[0], "file_name": f"{i}.png"})
        anns += target_annotations(i + 1, s, gt_boxes, areas, len(anns) + 1)
        out = det.detect(f.rgb)
        results += target_results(i + 1, out)
        # localization error of every detected target-class object
        tz = s.table_z
        for k, o in enumerate(s.objects):
            if o.spec.kind not in TARGETS or areas[k] < 30:
                continue
            cand = [j for j in range(len(out["scores"])) if out["class_names"][j] == o.spec.kind
                    and out["scores"][j] >= cfg0.score_threshold and _iou(out["boxes"][j], gt_boxes[k]) >= 0.5]
            if not cand:
                continue
            j = max(cand, key=lambda j: out["scores"][j])
            try:
                lo = localize.localize(o.spec.kind, out["boxes"][j], f.depth, f.intrinsics, f.T_world_cam, table_z=tz)
            except ValueError:
                continue
            loc_err.append(1000 * float(np.linalg.norm(lo.position - np.asarray(o.pos))))
        if target is None:
            continue
        cfg = dataclasses.replace(cfg0, target=target, seed=i)
        r = pipeline.run(f.rgb, f.depth, f.intrinsics, f.T_world_cam, det, cfg, table_z=tz,
                         ground_truth=truth_for(s.objects), detections=out)
        n_feas = sum(c["feasible"] for c in r.candidates)
        ok_truth = bool(r.success and r.execution and r.execution["on"] == "ground_truth")
        runs.append({"scene": i, "target": target, "status": r.status, "success": ok_truth,
                     "chosen": None if r.grasp is None else (f"{r.grasp['approach']} {r.grasp['preshape']}"
                                                           + (" wrap" if r.grasp.get("wrap") else "")
                                                           + {"left": " (left hand)", "both": " (both hands)"}.get(
                                                               r.grasp["hand"], "")),
                     "executed_on": None if r.execution is None else r.execution["on"],
                     # what the executed grasp did to the other objects (reported, not part of success)
                     "neighbour_shift": None if r.execution is None else r.execution.get("neighbour_shift"),
                     "neighbour_tilt": None if r.execution is None else r.execution.get("neighbour_tilt"),
                     "candidates": len(r.candidates), "feasible": n_feas,
                     "validated_ok": sum(bool(c.get("success")) for c in r.candidates),
                     "hypotheses_held": None if r.grasp is None else r.grasp.get("hypotheses_held"),
                     "hypotheses": None if r.grasp is None else r.grasp.get("hypotheses"),
                     "occupancy_boxes": len(r.occupancy),
                     "timings": r.timings})
        # after every scene: the state so far, so an interrupted run can still be reported (--from-partial)
        (out_dir / "pipeline_partial.json").write_text(json.dumps(
            {"scenes_done": n_done + 1, "images": images, "anns": anns, "results": results, "loc_err": loc_err,
             "runs": runs, "wall_s": time.perf_counter() - t_start}))
    wall = time.perf_counter() - t_start
    return _report(args, images, anns, results, loc_err, runs, wall, out_dir)


NEIGHBOUR_TILT_DEG, NEIGHBOUR_SHIFT_CM = 30, 2


def _disturbed(runs) -> dict:
    """Executed runs whose grasp knocked a neighbour over (it ends leaning more than NEIGHBOUR_TILT_DEG) or
    pushed one (more than NEIGHBOUR_SHIFT_CM on the table), from the execution's neighbour measures."""
    ex = [r for r in runs if r.get("neighbour_tilt") is not None]
    tilt = [r for r in ex if r["neighbour_tilt"] > np.radians(NEIGHBOUR_TILT_DEG)]
    push = [r for r in ex if r["neighbour_shift"] > NEIGHBOUR_SHIFT_CM / 100]
    return {"executed": len(ex), "knocked_over": len(tilt), "pushed": len(push),
            "knocked_over_scenes": [r["scene"] for r in tilt], "pushed_scenes": [r["scene"] for r in push]}


def _report(args, images, anns, results, loc_err, runs, wall, out) -> int:
    import jax

    from jaxdet.evaluate import coco_metrics
    from jaxhand.objects import CLASSES
    gt = {"images": images, "annotations": anns,
          "categories": [{"id": CLASSES.index(c) + 1, "name": c} for c in CLASSES]}
    m = coco_metrics(gt, results)
    per_class = {}
    for c in TARGETS:
        rs = [r for r in runs if r["target"] == c]
        per_class[c] = {"runs": len(rs), "success": float(np.mean([r["success"] for r in rs])) if rs else float("nan")}
    planned = [r for r in runs if r["candidates"] > 0]
    summary = {
        "scenes": args.scenes, "seed": args.seed, "physics": args.physics,
        "hardware": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__} "
                    f"on {jax.devices()[0].platform}",
        "wall_s": round(wall, 1),
        "detection_ap50_targets": m["coco"]["AP50"], "detection_ap_targets": m["coco"]["AP"],
        "per_class_ap50": {c: m["per_class_ap50"].get(c) for c in TARGETS},
        "localization_error_mm": {"n": len(loc_err), "median": float(np.median(loc_err)) if loc_err else None,
                                  "p95": float(np.percentile(loc_err, 95)) if loc_err else None},
        "ik": {"runs_with_feasible": float(np.mean([r["feasible"] > 0 for r in planned])) if planned else None,
               "feasible_share": float(sum(r["feasible"] for r in planned) / max(1, sum(r["candidates"] for r in planned)))},
        "executed_success": per_class,
        "status_counts": {s: sum(r["status"] == s for r in runs) for s in sorted({r["status"] for r in runs})},
        "neighbours_disturbed": _disturbed(runs),
        "runs": runs,
    }
    (out / "pipeline.json").write_text(json.dumps(summary, indent=1))
    le = summary["localization_error_mm"]
    lines = [
        "# Pipeline evaluation", "",
        f"`python experiments/pipeline_eval.py --scenes {args.scenes} --seed {args.seed} --physics {args.physics} "
        f"--hypotheses {args.hypotheses} --rollouts {args.rollouts}"
        + (f" --refine {args.refine}" if getattr(args, "refine", None) is not None else "")
        + "".join(f" --set {kv}" for kv in getattr(args, "set", None) or [])
        + (f" --only {args.only}" if getattr(args, "only", None) else "") + "` "
        f"on {summary['hardware']}; {wall / 60:.1f} min wall. Scenes drawn with seed {args.seed} (the shipped "
        "detector was trained on seed 2026 scenes); grasps executed on the true objects among the "
        "scene's other true objects (MuJoCo C).", "",
        "| metric | value | target |", "|---|---|---|",
        f"| detection AP50, target classes (pycocotools) | {summary['detection_ap50_targets']:.3f} | |",
        f"| 3D localization error, median (n = {le['n']}) | {le['median']:.1f} mm | <= 10 mm |" if le["n"] else
        "| 3D localization error | no detections | <= 10 mm |",
        f"| 3D localization error, 95th percentile | {le['p95']:.1f} mm | |" if le["n"] else None,
        f"| runs with an IK-feasible grasp candidate | {summary['ik']['runs_with_feasible']:.1%} | |"
        if summary["ik"]["runs_with_feasible"] is not None else None,
        f"| IK-feasible share of all planned candidates | {summary['ik']['feasible_share']:.1%} | |",
    ]
    for c in TARGETS:
        pc = per_class[c]
        lines.append(f"| executed-grasp success, {c} ({pc['runs']} runs) | {pc['success']:.0%} | >= 90% |")
    lines += ["", "Per-class AP50: " + ", ".join(f"{c} {v:.3f}" for c, v in summary["per_class_ap50"].items()
                                                 if v is not None), "",
              "Run outcomes: " + ", ".join(f"{k} {v}" for k, v in summary["status_counts"].items()), ""]
    nd = summary["neighbours_disturbed"]
    if nd["executed"]:
        lines += [f"Neighbours disturbed by the executed grasp (reported, not counted in success): one knocked over "
                  f"(leaning > {NEIGHBOUR_TILT_DEG} deg) in {nd['knocked_over']} of {nd['executed']} executed runs, one "
                  f"pushed > {NEIGHBOUR_SHIFT_CM} cm in {nd['pushed']}.", ""]
    (out / "pipeline.md").write_text("\n".join(l for l in lines if l is not None) + "\n")
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
