"""Metrics: jaxdet.evaluate against pycocotools called directly, and VOC AP against hand-computed values."""
import contextlib
import io
import json

import cv2
import numpy as np
import pytest
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from jaxdet import evaluate as E
from jaxdet.data.coco import DetectionDataset, ImageRecord


def _dataset(rng, n_img=6, k=3):
    recs = []
    for i in range(n_img):
        n = rng.integers(0, 5)
        xy = rng.uniform(0, 150, (n, 2))
        wh = rng.uniform(4, 120, (n, 2))
        b = np.concatenate([xy, np.minimum(xy + wh, 200)], 1).astype(np.float32)
        recs.append(ImageRecord(path=f"im{i}.png", width=200, height=200, boxes=b,
                                labels=rng.integers(0, k, n).astype(np.int32), image_id=100 + i))
    recs[0].crowd_boxes = np.array([[0, 0, 50, 50]], np.float32)
    recs[0].crowd_labels = np.array([1], np.int32)
    return DetectionDataset(recs, ("a", "b", "c"), (5, 9, 2))


def _dets(rng, ds):
    out = []
    for r in ds.records:
        jitter = r.boxes + rng.normal(0, 6, r.boxes.shape)
        extra = rng.uniform(0, 150, (3, 2))
        extra = np.concatenate([extra, extra + 30], 1)
        b = np.concatenate([jitter, extra]).astype(np.float32)
        lab = np.concatenate([r.labels, rng.integers(0, 3, 3)]).astype(np.int32)
        out.append({"boxes": b, "scores": rng.uniform(0, 1, len(b)), "labels": lab})
    return out


def test_coco_metrics_equal_pycocotools_direct(tmp_path):
    from jaxdet.data.coco import dataset_to_coco

    rng = np.random.default_rng(0)
    ds = _dataset(rng)
    dets = _dets(rng, ds)
    gt_path = tmp_path / "gt.json"
    gt_path.write_text(json.dumps(dataset_to_coco(ds)))
    res = E.detections_to_coco_results(ds, dets)
    res_path = tmp_path / "res.json"
    res_path.write_text(json.dumps(res))
    with contextlib.redirect_stdout(io.StringIO()):
        cgt = COCO(str(gt_path))
        ev = COCOeval(cgt, cgt.loadRes(str(res_path)), "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    out = E.evaluate_detections(ds, dets, gt=str(gt_path))
    assert list(out["coco"]) == list(E.COCO_METRIC_NAMES)
    np.testing.assert_allclose([out["coco"][n] for n in E.COCO_METRIC_NAMES], ev.stats, rtol=0, atol=1e-12)
    # per-class AP: the mean of pycocotools' precision array for that category (all areas, 100 dets)
    for k, name in enumerate(ds.class_names):
        kk = ev.params.catIds.index(ds.category_ids[k])
        p = ev.eval["precision"][:, :, kk, 0, 2]
        np.testing.assert_allclose(out["per_class_ap"][name], p[p > -1].mean())
    # converting the dataset in memory gives the same numbers as the json file
    out2 = E.evaluate_detections(ds, dets)
    np.testing.assert_allclose(list(out2["coco"].values()), ev.stats, atol=1e-12)


def test_perfect_and_empty_detections():
    rng = np.random.default_rng(1)
    ds = _dataset(rng)
    perfect = [{"boxes": r.boxes, "scores": np.linspace(1, 0.5, len(r.boxes)), "labels": r.labels}
               for r in ds.records]
    out = E.evaluate_detections(ds, perfect, voc=True)
    assert out["coco"]["AP"] == pytest.approx(1.0) and out["coco"]["AP50"] == pytest.approx(1.0)
    assert out["voc07"]["mAP"] == pytest.approx(1.0) and out["voc"]["mAP"] == pytest.approx(1.0)
    empty = [{"boxes": np.zeros((0, 4)), "scores": np.zeros(0), "labels": np.zeros(0, int)} for _ in ds.records]
    out = E.evaluate_detections(ds, empty, voc=True)
    assert out["coco"]["AP"] == 0.0 and out["voc07"]["mAP"] == 0.0


def test_voc_ap_hand_computed():
    # 3 GT boxes of one class (plus one difficult), detections in score order: TP, FP (duplicate), on-difficult
    # (ignored), FP (background), TP.
    g = np.array([[0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 50]], np.float32)
    rec = ImageRecord("x.png", 100, 100, g, np.zeros(3, np.int32), 1,
                      crowd_boxes=np.array([[60, 60, 70, 70]], np.float32), crowd_labels=np.zeros(1, np.int32))
    ds = DetectionDataset([rec], ("obj",), (1,))
    dets = [{"boxes": np.array([[0, 0, 10, 10], [0, 0, 10, 11], [60, 60, 70, 70], [80, 80, 90, 90],
                                [20, 20, 30, 31]], np.float32),
             "scores": np.array([0.9, 0.8, 0.7, 0.6, 0.5]), "labels": np.zeros(5, int)}]
    # rec = [1/3, 1/3, 1/3, 2/3], prec = [1, 1/2, 1/3, 1/2]
    v07 = E.voc_metrics(ds, dets, use_07_metric=True)
    assert v07["per_class_ap"]["obj"] == pytest.approx((4 * 1 + 3 * 0.5) / 11)
    va = E.voc_metrics(ds, dets, use_07_metric=False)
    assert va["per_class_ap"]["obj"] == pytest.approx(1 / 3 * 1 + 1 / 3 * 0.5)
    assert np.isnan(E.voc_metrics(DetectionDataset([rec], ("obj", "none"), (1, 2)), dets)["per_class_ap"]["none"])


def test_bad_detections_raise():
    ds = _dataset(np.random.default_rng(2))
    with pytest.raises(ValueError, match="detections for 1 images"):
        E.evaluate_detections(ds, [{"boxes": [], "scores": [], "labels": []}])
    bad = [{"boxes": np.zeros((1, 4)), "scores": [np.nan], "labels": [0]} for _ in ds.records]
    with pytest.raises(ValueError, match="NaN"):
        E.detections_to_coco_results(ds, bad)
    bad = [{"boxes": np.zeros((1, 4)), "scores": [1.0], "labels": [7]} for _ in ds.records]
    with pytest.raises(ValueError, match="labels must lie"):
        E.detections_to_coco_results(ds, bad)


def test_report_markdown_and_chart(tmp_path):
    rng = np.random.default_rng(3)
    ds = _dataset(rng)
    dets = _dets(rng, ds)
    by = {"2000": E.evaluate_detections(ds, dets, voc=True), "300": E.evaluate_detections(ds, dets[:0] + [
        {"boxes": d["boxes"][:1], "scores": d["scores"][:1], "labels": d["labels"][:1]} for d in dets], voc=True)}
    report = dict(by["2000"], by_proposals=by, num_images=len(ds))
    md = E.markdown_summary(report)
    assert "| AP50 |" in md and "2000 proposals" in md and "300 proposals" in md and "| b |" in md
    assert "mAP (2007, 11-point)" in md
    paths = E.write_report(report, str(tmp_path / "rep.json"))
    loaded = json.loads(open(paths["json"]).read())
    assert set(loaded["coco"]) == set(E.COCO_METRIC_NAMES)
    img = cv2.imread(paths["png"])
    assert img is not None and img.shape[1] == 900
    # bar lengths are proportional to AP
    chart = E.draw_ap_bar_chart(["x", "y", "z"], [1.0, 0.5, float("nan")], str(tmp_path / "c.png"))
    bar = np.all(chart == (180, 110, 40), axis=-1)
    rows = [40 + i * 26 + 11 for i in range(3)]
    lens = [bar[r].sum() for r in rows]
    assert abs(lens[1] / lens[0] - 0.5) < 0.02 and lens[2] <= 2
    with pytest.raises(ValueError, match="names"):
        E.draw_ap_bar_chart(["x"], [0.1, 0.2], str(tmp_path / "d.png"))
