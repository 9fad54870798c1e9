"""Evaluation of the whole pipeline on seeded rendered scenes (what ``experiments/pipeline/pipeline_eval.py`` runs).

For scene i (``jaxhand.world.scene.sample_scene(np.random.default_rng([SEED, i]))``) :func:`evaluate` renders
the RGB-D frame, runs the detector, and then the pipeline for one target: the scene's classes among cube, cup,
bowl, bottle taken in turn (scene i targets the (i mod n)-th of them that the scene holds), with the chosen grasp
executed on the true object among the scene's other true objects.

Measured (:func:`write_report`: ``pipeline.md`` and ``pipeline.json``):
  detection AP50 (pycocotools, visible-pixel boxes as ground truth) of the target classes over all scenes;
  3D localization error of every detected target-class object (IoU >= 0.5 with its ground truth, same class):
    median and 95th percentile, millimetres;
  IK success: share of runs with at least one IK-feasible candidate, and share of feasible candidates;
  executed-grasp success per class (a run whose target was not detected, or had no valid grasp, counts as a
    failure of that class); what the executed grasps did to the neighbours.

The scene and target of run i (:func:`scene_and_target`), the ground truth handed to the pipeline
(:func:`truth_for`) and the ``--set`` overrides (:func:`apply_overrides`) are shared with the experiments that
re-run chosen scenes (``diagnose_runs.py``, ``target_choice_eval.py``, ``localization_eval.py``).
"""
from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

__all__ = ["TARGETS", "iou", "scene_and_target", "target_annotations", "target_results", "truth_for",
           "apply_overrides", "evaluate", "write_report"]

TARGETS = ("cube", "cup", "bowl", "bottle")


def iou(a, b) -> float:
    """Intersection over union of two xyxy boxes (pixels)."""
    x0, y0 = np.maximum(a[0], b[0]), np.maximum(a[1], b[1])
    x1, y1 = np.minimum(a[2], b[2]), np.minimum(a[3], b[3])
    inter = max(x1 - x0, 0.0) * max(y1 - y0, 0.0)
    ua = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / ua if ua > 0 else 0.0


def scene_and_target(seed: int, i: int, sensor: str = "ideal"):
    """Scene ``i`` of ``seed``, its rendered frame as the ``sensor`` (a :mod:`jaxhand.world.sensor` preset name,
    seeded by ``frame_seed(seed, i)``) reports it, and its target class (the (i mod n)-th of the target classes it
    holds; None when it holds none). Shared with ``diagnose_runs.py``, so both see the same runs."""
    from jaxhand.world import scene as sc
    from jaxhand.world import sensor as sensor_model

    s = sc.sample_scene(np.random.default_rng([seed, i]))
    f = sensor_model.apply(sc.render(s), sensor, sensor_model.frame_seed(seed, i))
    present = [c for c in TARGETS if any(o.spec.kind == c for o in s.objects)]
    return s, f, (present[i % len(present)] if present else None)


def target_annotations(image_id: int, s, gt_boxes, areas, first_id: int) -> list:
    """COCO ground truth of one scene: the visible boxes (``gt_boxes [n, 4]`` xyxy, ``areas [n]`` pixels, from
    ``scene.visible_boxes``) of its target-class objects with at least 30 pixels, ids from ``first_id``."""
    from jaxhand.world.objects import CLASSES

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
    from jaxhand.world.objects import CLASSES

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


def localization_errors(s, frame, det: dict, gt_boxes, areas, score_threshold: float) -> list:
    """Millimetres between each detected target-class object of scene ``s`` and its localization: the
    best-scoring detection of its class (score >= ``score_threshold``, IoU >= 0.5 with its visible box) localized
    on the rendered ``frame`` at the scene's table height; objects under 30 visible pixels are skipped."""
    from jaxhand.perception import localize

    errors = []
    for k, o in enumerate(s.objects):
        if o.spec.kind not in TARGETS or areas[k] < 30:
            continue
        cand = [j for j in range(len(det["scores"])) if det["class_names"][j] == o.spec.kind
                and det["scores"][j] >= score_threshold and iou(det["boxes"][j], gt_boxes[k]) >= 0.5]
        if not cand:
            continue
        j = max(cand, key=lambda j: det["scores"][j])
        try:
            lo = localize.localize(o.spec.kind, det["boxes"][j], frame.depth, frame.intrinsics, frame.T_world_cam,
                                   table_z=s.table_z)
        except ValueError:
            continue
        errors.append(1000 * float(np.linalg.norm(lo.position - np.asarray(o.pos))))
    return errors


def run_record(scene: int, target: str, r) -> dict:
    """The report's record of one pipeline run ``r`` (a ``PipelineResult``) on scene ``scene``: its status,
    whether the grasp executed on the true object held, the chosen grasp in words, what it did to the neighbours
    (reported, not part of success), candidate counts, hypotheses held and timings."""
    g, ex = r.grasp, r.execution
    chosen = None if g is None else (f"{g['approach']} {g['preshape']}" + (" wrap" if g.get("wrap") else "")
                                     + {"left": " (left hand)", "both": " (both hands)"}.get(g["hand"], ""))
    return {"scene": scene, "target": target, "status": r.status,
            "success": bool(r.success and ex and ex["on"] == "ground_truth"),
            "chosen": chosen, "executed_on": None if ex is None else ex["on"],
            "neighbour_shift": None if ex is None else ex.get("neighbour_shift"),
            "neighbour_tilt": None if ex is None else ex.get("neighbour_tilt"),
            "candidates": len(r.candidates), "feasible": sum(c["feasible"] for c in r.candidates),
            "validated_ok": sum(bool(c.get("success")) for c in r.candidates),
            "hypotheses_held": None if g is None else g.get("hypotheses_held"),
            "hypotheses": None if g is None else g.get("hypotheses"),
            "occupancy_boxes": len(r.occupancy), "timings": r.timings}


def evaluate(seed: int, scene_ids, detector, config, out_dir, *, progress: bool = True,
             sensor: str = "ideal") -> dict:
    """Runs the evaluation on scenes ``scene_ids`` of ``seed`` (module docstring), their frames as ``sensor``
    reports them (:func:`scene_and_target`), with ``detector`` (a ``jaxdet.Detector``) and the pipeline ``config`` (its ``target`` and ``seed`` are set per scene: the scene's
    target class and its index). After every scene the state so far goes to ``out_dir/pipeline_partial.json``,
    so an interrupted run can still be reported.

    Returns: dict ``images``, ``anns``, ``results`` (COCO ground truth and detections of the target classes),
    ``loc_err`` (millimetres), ``runs`` (:func:`run_record` each), ``scenes_done`` and ``wall_s``, the arguments
    of :func:`write_report`.
    """
    from tqdm import tqdm

    from jaxhand import pipeline
    from jaxhand.world import scene as sc

    st = {"images": [], "anns": [], "results": [], "loc_err": [], "runs": [], "sensor": sensor}
    t_start = time.perf_counter()
    for n_done, i in enumerate(tqdm(scene_ids, desc="scenes", disable=not progress)):
        s, f, target = scene_and_target(seed, i, sensor)
        gt_boxes, areas = sc.visible_boxes(f.segmentation, len(s.objects), min_area=30)
        st["images"].append({"id": i + 1, "width": f.rgb.shape[1], "height": f.rgb.shape[0], "file_name": f"{i}.png"})
        st["anns"] += target_annotations(i + 1, s, gt_boxes, areas, len(st["anns"]) + 1)
        out = detector.detect(f.rgb)
        st["results"] += target_results(i + 1, out)
        st["loc_err"] += localization_errors(s, f, out, gt_boxes, areas, config.score_threshold)
        if target is not None:
            cfg = dataclasses.replace(config, target=target, seed=i)
            r = pipeline.run(f.rgb, f.depth, f.intrinsics, f.T_world_cam, detector, cfg, table_z=s.table_z,
                             ground_truth=truth_for(s.objects), detections=out)
            st["runs"].append(run_record(i, target, r))
        st.update(scenes_done=n_done + 1, wall_s=time.perf_counter() - t_start)
        (Path(out_dir) / "pipeline_partial.json").write_text(json.dumps(st))
    return st


NEIGHBOUR_TILT_DEG, NEIGHBOUR_SHIFT_CM = 30, 2


def disturbed(runs) -> dict:
    """Executed runs whose grasp knocked a neighbour over (it ends leaning more than NEIGHBOUR_TILT_DEG) or
    pushed one (more than NEIGHBOUR_SHIFT_CM on the table), from the execution's neighbour measures."""
    ex = [r for r in runs if r.get("neighbour_tilt") is not None]
    tilt = [r for r in ex if r["neighbour_tilt"] > np.radians(NEIGHBOUR_TILT_DEG)]
    push = [r for r in ex if r["neighbour_shift"] > NEIGHBOUR_SHIFT_CM / 100]
    return {"executed": len(ex), "knocked_over": len(tilt), "pushed": len(push),
            "knocked_over_scenes": [r["scene"] for r in tilt], "pushed_scenes": [r["scene"] for r in push]}


def write_report(args, images, anns, results, loc_err, runs, wall, out) -> dict:
    """Writes ``out/pipeline.json`` (the summary and every run) and ``out/pipeline.md`` (the table) and prints
    the summary.

    Args: ``args`` with the run's settings (``scenes``, ``seed``, ``physics``, ``hypotheses``, ``rollouts``,
    ``refine``, ``set``, ``only``, ``sensor``: they name the command in the report); the COCO ``images``, ``anns`` and
    detection ``results`` of the target classes; ``loc_err`` millimetres; ``runs`` records of :func:`evaluate`;
    ``wall`` seconds; ``out`` a directory. Returns the summary dict.
    """
    import jax

    from jaxdet.evaluate import coco_metrics
    from jaxhand.world.objects import CLASSES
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
        "sensor": getattr(args, "sensor", "ideal"),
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
        "neighbours_disturbed": disturbed(runs),
        "runs": runs,
    }
    (out / "pipeline.json").write_text(json.dumps(summary, indent=1))
    le = summary["localization_error_mm"]
    lines = [
        "# Pipeline evaluation", "",
        f"`python experiments/pipeline/pipeline_eval.py --scenes {args.scenes} --seed {args.seed} --physics {args.physics} "
        f"--hypotheses {args.hypotheses} --rollouts {args.rollouts}"
        + (f" --refine {args.refine}" if getattr(args, "refine", None) is not None else "")
        + "".join(f" --set {kv}" for kv in getattr(args, "set", None) or [])
        + (f" --only {args.only}" if getattr(args, "only", None) else "")
        + f" --sensor {getattr(args, 'sensor', 'ideal')}` "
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
    return summary

