"""Detection metrics and reports: COCO's 12 numbers (pycocotools), per-class AP, PASCAL VOC mAP, Table 3 / Figure 5.

* :func:`coco_metrics` runs pycocotools' ``COCOeval`` (bbox) and returns the 12 summary numbers under the names
  ``AP, AP50, AP75, APS, APM, APL, AR1, AR10, AR100, ARS, ARM, ARL`` (``stats[0..11]`` in that order) plus
  per-class AP (IoU 0.5:0.95, all areas, 100 detections) and per-class AP50.
* :func:`voc_metrics` is the VOC devkit's ``voc_eval`` in NumPy: greedy matching in descending score order at
  IoU > 0.5, difficult objects neither true nor false positives, AP by the 2007 11-point rule or the
  2010+ area under the interpolated precision envelope.
* :func:`evaluate_detector` runs a detector over a dataset for each test proposal count (the seed's Table 3),
  :func:`markdown_summary` renders a report, :func:`draw_ap_bar_chart` draws per-class AP as a PNG with
  OpenCV (the seed's Figure 5).

Detections are given per image, in original image pixels: dicts with ``boxes`` float [D, 4] xyxy,
``scores`` [D], ``labels`` int [D] in ``0..K-1`` (the dataset's label order).
"""
from __future__ import annotations

import contextlib
import io
import json
import os
from collections.abc import Sequence

import numpy as np

from jaxdet.data.coco import DetectionDataset, dataset_to_coco

__all__ = [
    "COCO_METRIC_NAMES",
    "TABLE3_ROWS",
    "detections_to_coco_results",
    "coco_metrics",
    "voc_ap",
    "voc_metrics",
    "evaluate_detections",
    "evaluate_detector",
    "markdown_summary",
    "draw_ap_bar_chart",
    "write_report",
]

COCO_METRIC_NAMES = ("AP", "AP50", "AP75", "APS", "APM", "APL", "AR1", "AR10", "AR100", "ARS", "ARM", "ARL")
TABLE3_ROWS = ("AP", "AP50", "AP75", "APS", "APM", "APL", "ARS", "ARM", "ARL")


def _check_dets(dets, n_images):
    if len(dets) != n_images:
        raise ValueError(f"got detections for {len(dets)} images, the dataset has {n_images}")
    out = []
    for i, d in enumerate(dets):
        try:
            b = np.asarray(d["boxes"], np.float64).reshape(-1, 4)
            s = np.asarray(d["scores"], np.float64).reshape(-1)
            lab = np.asarray(d["labels"], np.int64).reshape(-1)
        except (KeyError, ValueError) as e:
            raise ValueError(f"detections[{i}] needs boxes [D,4], scores [D], labels [D]: {e}") from None
        if not (len(b) == len(s) == len(lab)):
            raise ValueError(f"detections[{i}]: boxes {len(b)}, scores {len(s)}, labels {len(lab)} differ in length")
        if not (np.all(np.isfinite(b)) and np.all(np.isfinite(s))):
            raise ValueError(f"detections[{i}] contains NaN or inf boxes/scores")
        out.append((b, s, lab))
    return out


def detections_to_coco_results(ds: DetectionDataset, dets: Sequence[dict]) -> list[dict]:
    """COCO results list (``image_id``, ``category_id``, ``bbox`` [x, y, w, h], ``score``) of per-image detections.

    Raises ValueError for a length mismatch, malformed entries, NaN, or labels outside ``0..K-1``.
    """
    cat_ids = [cid if cid >= 0 else i + 1 for i, cid in enumerate(ds.category_ids)]
    res = []
    for rec, (b, s, lab) in zip(ds.records, _check_dets(dets, len(ds.records))):
        if len(lab) and (lab.min() < 0 or lab.max() >= len(cat_ids)):
            raise ValueError(f"image {rec.image_id}: detection labels must lie in 0..{len(cat_ids) - 1}")
        for bb, sc, la in zip(b, s, lab):
            res.append({"image_id": int(rec.image_id), "category_id": int(cat_ids[int(la)]),
                        "bbox": [float(bb[0]), float(bb[1]), float(bb[2] - bb[0]), float(bb[3] - bb[1])],
                        "score": float(sc)})
    return res


def _coco_gt(gt):
    from pycocotools.coco import COCO

    if isinstance(gt, COCO):
        gt.dataset.setdefault("info", {})  # pycocotools' loadRes needs it; many hand-made files lack it
        return gt
    if isinstance(gt, (str, os.PathLike)):
        with contextlib.redirect_stdout(io.StringIO()):
            c = COCO(str(gt))
        c.dataset.setdefault("info", {})
        return c
    if isinstance(gt, DetectionDataset):
        gt = dataset_to_coco(gt)
    if not isinstance(gt, dict):
        raise TypeError(f"ground truth must be a COCO object, a path, a dict or a DetectionDataset, got {type(gt)}")
    c = COCO()
    c.dataset = dict(gt)
    c.dataset.setdefault("info", {})
    with contextlib.redirect_stdout(io.StringIO()):
        c.createIndex()
    return c


def coco_metrics(gt, results: list[dict], class_names: Sequence[str] | None = None) -> dict:
    """COCO bbox evaluation by pycocotools.

    Args:
      gt: pycocotools ``COCO``, path to a COCO json, COCO dict or :class:`DetectionDataset`.
      results: COCO results list (see :func:`detections_to_coco_results`); may be empty.
      class_names: order of the per-class tables (matched to the gt's category names; default: the gt's
        categories in id order).

    Returns:
      dict ``coco`` {name: float} with the 12 :data:`COCO_METRIC_NAMES` (pycocotools gives -1 where a metric
      has no ground truth), ``per_class_ap`` {name: AP@[.5:.95]}, ``per_class_ap50`` {name: AP@.5}
      (NaN for classes without ground truth).
    """
    from pycocotools.cocoeval import COCOeval

    cgt = _coco_gt(gt)
    with contextlib.redirect_stdout(io.StringIO()):
        if results:
            cdt = cgt.loadRes(list(results))
        else:
            from pycocotools.coco import COCO

            cdt = COCO()
            cdt.dataset = {"images": list(cgt.dataset["images"]), "categories": list(cgt.dataset["categories"]),
                           "annotations": []}
            cdt.createIndex()
        ev = COCOeval(cgt, cdt, "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    stats = [float(x) for x in ev.stats]
    prec = ev.eval["precision"]  # [T, R, K, A, M], K in the order of ev.params.catIds
    per_all, per50_all = {}, {}
    for kk, cid in enumerate(ev.params.catIds):
        name = cgt.cats[cid]["name"]
        p = prec[:, :, kk, 0, -1]
        per_all[name] = float(np.mean(p[p > -1])) if np.any(p > -1) else float("nan")
        p50 = prec[0, :, kk, 0, -1]
        per50_all[name] = float(np.mean(p50[p50 > -1])) if np.any(p50 > -1) else float("nan")
    names = list(class_names) if class_names is not None else list(per_all)
    per = {n: per_all.get(n, float("nan")) for n in names}
    per50 = {n: per50_all.get(n, float("nan")) for n in names}
    return {"coco": dict(zip(COCO_METRIC_NAMES, stats)), "per_class_ap": per, "per_class_ap50": per50}


def voc_ap(recall: np.ndarray, precision: np.ndarray, use_07_metric: bool = True) -> float:
    """VOC average precision of a recall/precision curve (in detection order).

    ``use_07_metric``: mean over recall thresholds 0, 0.1, ..., 1 of the max precision at recall >= t
    (VOC2007). Otherwise the area under the monotone precision envelope (VOC2010+).
    """
    rec = np.asarray(recall, np.float64)
    prec = np.asarray(precision, np.float64)
    if use_07_metric:
        ap = 0.0
        for t in np.arange(0.0, 1.1, 0.1):
            p = np.max(prec[rec >= t]) if np.any(rec >= t) else 0.0
            ap += p / 11.0
        return float(ap)
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[0.0], prec, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    i = np.where(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[i + 1] - mrec[i]) * mpre[i + 1]))


def _iou_one_many(b, gts):
    ix1 = np.maximum(gts[:, 0], b[0])
    iy1 = np.maximum(gts[:, 1], b[1])
    ix2 = np.minimum(gts[:, 2], b[2])
    iy2 = np.minimum(gts[:, 3], b[3])
    inter = np.maximum(ix2 - ix1, 0.0) * np.maximum(iy2 - iy1, 0.0)
    union = (b[2] - b[0]) * (b[3] - b[1]) + (gts[:, 2] - gts[:, 0]) * (gts[:, 3] - gts[:, 1]) - inter
    return inter / np.maximum(union, 1e-12)


def voc_metrics(ds: DetectionDataset, dets: Sequence[dict], *, iou_threshold: float = 0.5,
                use_07_metric: bool = True) -> dict:
    """PASCAL VOC per-class AP and mAP (the devkit's ``voc_eval``).

    Ground truth: ``ds.records[i].boxes`` (counted) and ``crowd_boxes`` (VOC "difficult": ignored).

    Returns:
      dict ``mAP`` (mean over classes with ground truth), ``per_class_ap`` {name: AP or NaN}, ``metric``
      (``"voc07_11pt"`` or ``"voc_area"``), ``iou_threshold``.
    """
    parsed = _check_dets(dets, len(ds.records))
    per = {}
    for k, name in enumerate(ds.class_names):
        gts, dif, det_img, det_box, det_score = [], [], [], [], []
        npos = 0
        for i, (rec, (b, s, lab)) in enumerate(zip(ds.records, parsed)):
            g = np.concatenate([rec.boxes[rec.labels == k], rec.crowd_boxes[rec.crowd_labels == k]]).astype(np.float64)
            d = np.concatenate([np.zeros(int(np.sum(rec.labels == k)), bool),
                                np.ones(int(np.sum(rec.crowd_labels == k)), bool)])
            gts.append(g.reshape(-1, 4))
            dif.append(d)
            npos += int(np.sum(~d))
            m = lab == k
            det_img.append(np.full(int(m.sum()), i))
            det_box.append(b[m])
            det_score.append(s[m])
        if npos == 0:
            per[name] = float("nan")
            continue
        img = np.concatenate(det_img).astype(int)
        box = np.concatenate(det_box).reshape(-1, 4)
        score = np.concatenate(det_score)
        order = np.argsort(-score, kind="stable")
        img, box = img[order], box[order]
        used = [np.zeros(len(g), bool) for g in gts]
        tp = np.zeros(len(order))
        fp = np.zeros(len(order))
        for j in range(len(order)):
            g = gts[img[j]]
            if len(g) == 0:
                fp[j] = 1
                continue
            ov = _iou_one_many(box[j], g)
            jmax = int(np.argmax(ov))
            if ov[jmax] > iou_threshold:
                if dif[img[j]][jmax]:
                    continue
                if not used[img[j]][jmax]:
                    tp[j] = 1
                    used[img[j]][jmax] = True
                else:
                    fp[j] = 1
            else:
                fp[j] = 1
        tp, fp = np.cumsum(tp), np.cumsum(fp)
        rec_ = tp / npos
        prec_ = tp / np.maximum(tp + fp, np.finfo(np.float64).eps)
        per[name] = voc_ap(rec_, prec_, use_07_metric)
    vals = [v for v in per.values() if not np.isnan(v)]
    return {"mAP": float(np.mean(vals)) if vals else float("nan"), "per_class_ap": per,
            "metric": "voc07_11pt" if use_07_metric else "voc_area", "iou_threshold": iou_threshold}


def evaluate_detections(ds: DetectionDataset, dets: Sequence[dict], *, gt=None, voc: bool = False) -> dict:
    """All metrics of one set of detections.

    Args:
      ds: the dataset the detections belong to (image order = ``ds.records``).
      dets: per-image detection dicts in original pixels.
      gt: COCO ground truth to use instead of ``ds`` converted (e.g. the original json, for its areas).
      voc: also compute VOC mAP (2007 11-point and area-based).

    Returns:
      dict with ``coco``, ``per_class_ap``, ``per_class_ap50`` and, when ``voc``, ``voc07`` and ``voc``
      (each a :func:`voc_metrics` dict).
    """
    res = detections_to_coco_results(ds, dets)
    out = coco_metrics(gt if gt is not None else ds, res, class_names=ds.class_names)
    if voc:
        out["voc07"] = voc_metrics(ds, dets, use_07_metric=True)
        out["voc"] = voc_metrics(ds, dets, use_07_metric=False)
    return out


def evaluate_detector(detect_fn, ds: DetectionDataset, *, proposals: Sequence[int] = (), voc: bool = False,
                      gt=None, batch_size: int = 8, progress: bool = False, stream: bool = False) -> dict:
    """Run a detector over a dataset and evaluate, once per test proposal count.

    Args:
      detect_fn: ``detect_fn(images: list[uint8 HxWx3 RGB], num_proposals: int | None) -> list[dict]`` of
        per-image ``boxes`` (original pixels), ``scores``, ``labels``; with ``stream=True`` instead
        ``detect_fn(paths: list[str], num_proposals) -> iterator of dicts`` in the paths' order
        (:meth:`jaxdet.Detector.detect_stream`, which decodes the files on its own threads, ahead of the device).
      ds: dataset; images are read with OpenCV (BGR -> RGB).
      proposals: test post-NMS proposal counts to sweep (Table 3); empty = the detector's default only.
      voc, gt: see :func:`evaluate_detections`.
      batch_size: images read per ``detect_fn`` call (list form).
      progress: a tqdm bar per proposal count.

    Returns:
      dict: the first (or only) setting's metrics at top level (``coco``, ``per_class_ap``, ...), plus
      ``by_proposals`` {str(count): metrics} when ``proposals`` is given, and ``num_images``.

    Raises:
      FileNotFoundError / ValueError: an image that cannot be read.
    """
    counts = list(proposals) if proposals else [None]
    dets = {c: _run_over(detect_fn, ds, c, batch_size, progress, stream) for c in counts}
    results = {c: evaluate_detections(ds, dets[c], gt=gt, voc=voc) for c in counts}
    out = dict(results[counts[0]])
    if proposals:
        out["by_proposals"] = {str(c): results[c] for c in counts}
    out["num_images"] = len(ds.records)
    out["class_names"] = list(ds.class_names)
    return out


def _run_over(detect_fn, ds: DetectionDataset, count, batch_size: int, progress: bool, stream: bool) -> list:
    """Detections of every image of ``ds`` at one proposal count (see :func:`evaluate_detector`)."""
    from jaxdet.data.loader import load_image

    if stream:
        it = detect_fn([rec.path for rec in ds.records], count)
    else:
        it = (d for s in range(0, len(ds.records), batch_size)
              for d in detect_fn([load_image(rec.path) for rec in ds.records[s:s + batch_size]], count))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, total=len(ds.records), desc="eval" if count is None else f"eval ({count} proposals)",
                  unit="img")
    return list(it)


def _fmt(v):
    return "n/a" if v is None or (isinstance(v, float) and (np.isnan(v) or v < 0)) else f"{v:.3f}"


def markdown_summary(report: dict, title: str = "Detection results") -> str:
    """Markdown of a report from :func:`evaluate_detector`: COCO metrics (one column per proposal count, the
    seed's Table 3 layout), VOC mAP when present, per-class AP."""
    lines = [f"# {title}", ""]
    if "num_images" in report:
        lines += [f"{report['num_images']} images.", ""]
    if report.get("overrides"):
        lines += ["Test-time overrides: " + ", ".join(f"`{k}={v}`" for k, v in report["overrides"].items()) + ".",
                  ""]
    by = report.get("by_proposals") or {"default": report}
    cols = list(by)
    header = "| Metric | " + " | ".join(f"{c} proposals" if c != "default" else "value" for c in cols) + " |"
    lines += [header, "|" + "---|" * (len(cols) + 1)]
    for name in COCO_METRIC_NAMES:
        lines.append(f"| {name} | " + " | ".join(_fmt(by[c]["coco"][name]) for c in cols) + " |")
    if "voc07" in report:
        lines += ["", "| VOC | " + " | ".join(str(c) for c in cols) + " |", "|" + "---|" * (len(cols) + 1)]
        lines.append("| mAP (2007, 11-point) | " + " | ".join(_fmt(by[c]["voc07"]["mAP"]) for c in cols) + " |")
        lines.append("| mAP (area) | " + " | ".join(_fmt(by[c]["voc"]["mAP"]) for c in cols) + " |")
    lines += ["", "| Class | AP | AP50 |" + (" VOC07 AP |" if "voc07" in report else ""),
              "|---|---|---|" + ("---|" if "voc07" in report else "")]
    for name, ap in report["per_class_ap"].items():
        row = f"| {name} | {_fmt(ap)} | {_fmt(report['per_class_ap50'][name])} |"
        if "voc07" in report:
            row += f" {_fmt(report['voc07']['per_class_ap'][name])} |"
        lines.append(row)
    return "\n".join(lines) + "\n"


def draw_ap_bar_chart(names: Sequence[str], aps: Sequence[float], path: str, title: str = "AP per class",
                      *, width: int = 900, bar_height: int = 22) -> np.ndarray:
    """Horizontal bar chart of per-class AP (0..1) drawn with OpenCV and written to ``path`` (PNG).

    NaN APs (no ground truth) are drawn as an empty bar labelled ``n/a``.

    Returns:
      the uint8 [H, W, 3] BGR image written. Raises ValueError if lengths differ or the write fails.
    """
    import cv2

    names = list(names)
    aps = [float(a) for a in aps]
    if len(names) != len(aps):
        raise ValueError(f"{len(names)} names but {len(aps)} AP values")
    top, left, right, pad = 40, 170, 70, 4
    h = top + len(names) * (bar_height + pad) + 30
    img = np.full((h, width, 3), 255, np.uint8)
    cv2.putText(img, title, (10, 26), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 2, cv2.LINE_AA)
    span = width - left - right
    for t in np.linspace(0, 1, 6):
        x = int(left + t * span)
        cv2.line(img, (x, top - 5), (x, h - 25), (220, 220, 220), 1)
        cv2.putText(img, f"{t:.1f}", (x - 10, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (80, 80, 80), 1, cv2.LINE_AA)
    for i, (n, a) in enumerate(zip(names, aps)):
        y = top + i * (bar_height + pad)
        cv2.putText(img, n[:22], (8, y + bar_height - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        ok = not np.isnan(a)
        x2 = int(left + (min(max(a, 0.0), 1.0) if ok else 0.0) * span)
        cv2.rectangle(img, (left, y), (max(x2, left + 1), y + bar_height), (180, 110, 40), -1)
        cv2.putText(img, f"{a:.3f}" if ok else "n/a", (x2 + 5, y + bar_height - 6), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45, (0, 0, 0), 1, cv2.LINE_AA)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if not cv2.imwrite(path, img):
        raise ValueError(f"could not write PNG to {path}")
    return img


def write_report(report: dict, out_json: str) -> dict:
    """Write ``report`` as JSON, its markdown summary next to it (``.md``) and the per-class AP chart (``.png``).

    Returns {"json": path, "markdown": path, "png": path}. NaN values are written as null.
    """
    def clean(o):
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, float) and np.isnan(o):
            return None
        return o

    base = os.path.splitext(out_json)[0]
    os.makedirs(os.path.dirname(os.path.abspath(out_json)), exist_ok=True)
    with open(out_json, "w") as f:
        json.dump(clean(report), f, indent=2)
    md = base + ".md"
    with open(md, "w") as f:
        f.write(markdown_summary(report))
    png = base + "_per_class_ap.png"
    # Figure 5 plots VOC AP per class; without VOC metrics the COCO AP stands in.
    if "voc07" in report:
        per, title = report["voc07"]["per_class_ap"], "VOC2007 AP per class"
    else:
        per, title = report["per_class_ap"], "AP@[.5:.95] per class"
    names = list(per)
    draw_ap_bar_chart(names, [per[n] for n in names], png, title=title)
    return {"json": out_json, "markdown": md, "png": png}
