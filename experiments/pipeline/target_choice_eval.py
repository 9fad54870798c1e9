"""How often the pipeline's target choice (``jaxhand.pipeline.choose_target``) lands on a true object of the
target class, per class, on the scenes of ``pipeline_eval.py`` (same seeds, same target per scene).

For scene i of ``--seed``: the shipped detector's boxes, the pipeline's listing (score >= its threshold, a
graspable class), every listed box localized with the true table height, then ``choose_target`` with the
scene's target class. The choice is **on target** when its localized position lies within ``--radius`` (3 cm)
horizontally of a true object of that class, **wrong** when it lies farther, **none** when nothing was chosen
(the pipeline's "target absent"). No grasp is planned or simulated: a seed of 100 scenes takes minutes, not
the 40 of ``pipeline_eval.py``, so a change to the choice can be checked on the used seeds first. It also
prints the detector's COCO AP50 per target class on the same frames (pycocotools; ground truth: the visible
boxes of the target-class objects with at least 30 pixels, as ``pipeline_eval.py`` scores them), so a new
checkpoint (``--checkpoint``) can be judged on the pipeline's own scenes.

    python experiments/pipeline/target_choice_eval.py --seeds 777,4242,9001,5150 --scenes 100 \\
        [--cache /tmp/dets] [--out target_choice.json]

``--cache DIR`` keeps each seed's detections (JSON), so a second run (or the same script in another checkout,
to compare two versions of the choice) skips the detector.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402

from jaxhand.app.evaluation import TARGETS, scene_and_target, target_annotations, target_results  # noqa: E402


def _detections(seed, n, det, cache: Path | None):
    """Per scene: ``(scene, frame, target, detections)``; detections from ``cache`` when it has them."""
    from tqdm import tqdm

    path = None if cache is None else cache / f"detections_seed{seed}_n{n}.json"
    stored = json.loads(path.read_text()) if path is not None and path.exists() else None
    out, fresh = [], []
    for i in tqdm(range(n), desc=f"seed {seed}"):
        s, f, target = scene_and_target(seed, i)
        if stored is not None:
            d = stored[i]
        else:
            r = det.detect(f.rgb)
            d = {"boxes": np.asarray(r["boxes"], float).tolist(), "scores": np.asarray(r["scores"], float).tolist(),
                 "class_names": list(r["class_names"])}
        fresh.append(d)
        out.append((s, f, target, d))
    if path is not None and stored is None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(fresh))
    return out


def detection_ap50(frames) -> dict:
    """COCO AP50 per target class and over them (``"all"``) of the detections on ``frames`` (list of
    ``(scene, frame, target, detections)``), against the visible boxes of the target-class objects (segmentation
    render, at least 30 pixels), as ``pipeline_eval.py`` scores them."""
    from jaxdet.evaluate import coco_metrics
    from jaxhand.world import scene as sc
    from jaxhand.world.objects import CLASSES

    images, anns, results = [], [], []
    for n, (s, f, _, d) in enumerate(frames):
        images.append({"id": n + 1, "width": f.rgb.shape[1], "height": f.rgb.shape[0], "file_name": f"{n}.png"})
        gt_boxes, areas = sc.visible_boxes(f.segmentation, len(s.objects), min_area=30)
        anns += target_annotations(n + 1, s, gt_boxes, areas, len(anns) + 1)
        results += target_results(n + 1, d)
    gt = {"images": images, "annotations": anns,
          "categories": [{"id": CLASSES.index(c) + 1, "name": c} for c in CLASSES]}
    m = coco_metrics(gt, results)
    return {**{c: round(float(m["per_class_ap50"][c]), 4) for c in TARGETS}, "all": round(m["coco"]["AP50"], 4)}


def evaluate(s, f, target, d, radius: float) -> dict:
    """One scene's choice: ``{"class", "outcome", "error_mm"}`` (error: to the nearest true object of the
    class, horizontal, millimetres; None when nothing was chosen)."""
    from jaxhand.perception import localize
    from jaxhand import pipeline

    thr = pipeline.default_config()
    boxes = np.asarray(d["boxes"], np.float32).reshape(-1, 4)
    dets = [{"box": b.tolist(), "score": float(sc), "class_name": nm}
            for b, sc, nm in zip(boxes, d["scores"], d["class_names"])]
    located, relabel_as = pipeline.localize_detections(pipeline.listed(dets, thr.score_threshold), dets, boxes,
                                                       f.depth, f.intrinsics, f.T_world_cam, s.table_z)
    idx, _ = pipeline.choose_target(dets, located, target, relabel_as, thr.score_threshold,
                                    thr.target_score_threshold)
    if idx is None:
        return {"class": target, "outcome": "none", "error_mm": None}
    d_ = dets[idx]
    path = ("relabelled" if "relabelled_as" in d_ else "low score" if d_.get("low_score_target")
            else "fits" if localize.plausible(located[idx]) else "contradicted")
    p = located[idx].position[:2]
    err = min(float(np.linalg.norm(np.asarray(o.pos)[:2] - p)) for o in s.objects if o.spec.kind == target)
    return {"class": target, "outcome": "on target" if err <= radius else "wrong", "error_mm": round(1000 * err, 1),
            "score": dets[idx]["score"], "label": dets[idx]["class_name"], "path": path}


def main(argv=None) -> int:
    from jaxhand.app import demo

    ap = common.parser(__doc__)
    ap.add_argument("--seeds", default="777,4242,9001,5150")
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--radius", type=float, default=0.03, help="metres: on target within this distance")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--cache", default=None, help="directory for the detections of each seed")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    det = demo._detector(args.checkpoint)
    cache = None if args.cache is None else Path(args.cache)
    rows, frames = [], []
    for seed in (int(x) for x in args.seeds.split(",")):
        for i, (s, f, target, d) in enumerate(_detections(seed, args.scenes, det, cache)):
            frames.append((s, f, target, d))
            if target is not None:
                rows.append({"seed": seed, "scene": i, **evaluate(s, f, target, d, args.radius)})
    summary = {}
    for c in TARGETS + ("all",):
        sel = [r for r in rows if c == "all" or r["class"] == c]
        summary[c] = {k: sum(r["outcome"] == k for r in sel) for k in ("on target", "wrong", "none")}
        summary[c]["n"] = len(sel)
        print(f"{c:7s}", json.dumps(summary[c]))
    paths = sorted({r.get("path") for r in rows if r.get("path")})
    summary["by path"] = {p: {k: sum(r.get("path") == p and r["outcome"] == k for r in rows)
                              for k in ("on target", "wrong")} for p in paths}
    print("by path", json.dumps(summary["by path"]))
    summary["ap50"] = detection_ap50(frames)
    print("AP50", json.dumps(summary["ap50"]))
    for r in rows:
        if r["outcome"] != "on target":
            print(json.dumps(r))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"seeds": args.seeds, "scenes": args.scenes, "summary": summary,
                                              "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
