"""Confidence intervals for COCO AP over test images: a paired bootstrap of two detectors' results.

COCO's AP (pycocotools' ``COCOeval``) matches detections to ground truth image by image, then pools the
matches of all images per class. Resampling images therefore needs the matching only once: this module runs
``COCOeval.evaluate`` once per result set and re-pools the per-image matches for every bootstrap sample
(images drawn with replacement, the same draw for both result sets), following ``COCOeval.accumulate``'s
definition (101 recall points, precision made monotone, all areas, 100 detections per image). With every
image drawn once it gives pycocotools' own AP (``tests/test_bootstrap.py``).
"""
from __future__ import annotations

import contextlib
import io
from typing import Sequence

import numpy as np

__all__ = ["per_image_matches", "pooled_ap", "paired_bootstrap"]


def per_image_matches(gt, results: list[dict]):
    """``COCOeval.evaluate`` of ``results`` against ``gt`` (pycocotools ``COCO``, path or dict).

    Returns (evaluator, image ids in evaluation order); the evaluator's ``evalImgs`` hold the matches."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    with contextlib.redirect_stdout(io.StringIO()):
        if not isinstance(gt, COCO):
            c = COCO()
            if isinstance(gt, str):
                import json

                with open(gt) as f:
                    gt = json.load(f)
            c.dataset = {"info": {}, "licenses": [], **gt}
            c.createIndex()
            gt = c
        dt = gt.loadRes(list(results)) if results else COCO()
        if not results:
            dt.dataset = {"images": list(gt.dataset["images"]), "categories": list(gt.dataset["categories"]),
                          "annotations": []}
            dt.createIndex()
        ev = COCOeval(gt, dt, "bbox")
        ev.evaluate()
    return ev, list(ev.params.imgIds)


def pooled_ap(ev, image_index: np.ndarray, iou_index: Sequence[int] | None = None) -> float:
    """COCO AP (all areas, 100 detections) pooled over the images ``image_index`` (positions in
    ``ev.params.imgIds``; repeats count as often as they appear).

    ``iou_index``: which of ``ev.params.iouThrs`` to average (default all ten: AP@[.5:.95]; ``[0]`` gives
    AP50). Classes without ground truth in the sample are left out of the mean, as pycocotools does."""
    p = ev.params
    n_img, n_area = len(p.imgIds), len(p.areaRng)
    area = 0  # "all"
    max_det = p.maxDets[-1]
    t_idx = list(range(len(p.iouThrs))) if iou_index is None else list(iou_index)
    rec_thrs = p.recThrs
    values = []
    for k in range(len(p.catIds)):
        base = k * n_area * n_img + area * n_img
        es = [ev.evalImgs[base + i] for i in image_index]
        es = [e for e in es if e is not None]
        if not es:
            continue
        gt_ig = np.concatenate([e["gtIgnore"] for e in es])
        npig = int(np.count_nonzero(gt_ig == 0))
        if npig == 0:
            continue
        scores = np.concatenate([e["dtScores"][:max_det] for e in es])
        order = np.argsort(-scores, kind="mergesort")
        dtm = np.concatenate([e["dtMatches"][:, :max_det] for e in es], axis=1)[:, order]
        dt_ig = np.concatenate([e["dtIgnore"][:, :max_det] for e in es], axis=1)[:, order]
        tps = np.logical_and(dtm, np.logical_not(dt_ig))
        fps = np.logical_and(np.logical_not(dtm), np.logical_not(dt_ig))
        tp_sum = np.cumsum(tps, axis=1, dtype=np.float64)
        fp_sum = np.cumsum(fps, axis=1, dtype=np.float64)
        for t in t_idx:
            tp, fp = tp_sum[t], fp_sum[t]
            rc = tp / npig
            pr = tp / (fp + tp + np.spacing(1))
            pr = np.maximum.accumulate(pr[::-1])[::-1] if len(pr) else pr
            q = np.zeros(len(rec_thrs))
            inds = np.searchsorted(rc, rec_thrs, side="left")
            ok = inds < len(pr)
            q[ok] = pr[inds[ok]]
            values.append(q)
    return float(np.mean(values)) if values else float("nan")


def paired_bootstrap(gt, results_a: list[dict], results_b: list[dict], *, n_boot: int = 1000, seed: int = 0,
                     iou_index: Sequence[int] | None = None, image_ids: Sequence[int] | None = None) -> dict:
    """AP(a) - AP(b) on the test images and its 95% percentile interval over ``n_boot`` paired resamples.

    Args:
      gt: COCO ground truth (``COCO``, path or dict). results_a, results_b: COCO results lists of the two
        detectors on the same images.
      image_ids: restrict to these images (a subset such as ``dense``); default all of ``gt``'s.
      iou_index: see :func:`pooled_ap` (default AP@[.5:.95]).

    Returns: dict ``delta`` (on the images as they are), ``ap_a``, ``ap_b``, ``ci95`` [lo, hi],
      ``p_le_0`` (fraction of resamples with delta <= 0), ``n_images``, ``n_boot``.
    """
    ev_a, ids_a = per_image_matches(gt, results_a)
    ev_b, ids_b = per_image_matches(gt, results_b)
    if ids_a != ids_b:
        raise ValueError("the two evaluations list different images")
    pos = {iid: i for i, iid in enumerate(ids_a)}
    sel = np.array([pos[i] for i in (image_ids if image_ids is not None else ids_a)], np.int64)
    ap_a, ap_b = pooled_ap(ev_a, sel, iou_index), pooled_ap(ev_b, sel, iou_index)
    rng = np.random.default_rng(seed)
    deltas = np.empty(n_boot)
    for j in range(n_boot):
        draw = sel[rng.integers(0, len(sel), len(sel))]
        deltas[j] = pooled_ap(ev_a, draw, iou_index) - pooled_ap(ev_b, draw, iou_index)
    lo, hi = np.percentile(deltas, [2.5, 97.5])
    return {"delta": ap_a - ap_b, "ap_a": ap_a, "ap_b": ap_b, "ci95": [float(lo), float(hi)],
            "p_le_0": float(np.mean(deltas <= 0)), "n_images": int(len(sel)), "n_boot": int(n_boot)}
