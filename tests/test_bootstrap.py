"""jaxdet.bootstrap: the re-pooled AP against pycocotools' own COCOeval (identity sample, a subset, and a
sample with repeated images rebuilt as a dataset with duplicated images), and the paired interval."""
import contextlib
import io

import numpy as np
import pytest
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from jaxdet import bootstrap


def _synthetic(n_img=12, seed=0):
    rng = np.random.default_rng(seed)
    images, anns, res = [], [], []
    for i in range(1, n_img + 1):
        images.append({"id": i, "width": 200, "height": 150})
        for _ in range(rng.integers(1, 5)):
            x, y = rng.uniform(0, 150), rng.uniform(0, 100)
            w, h = rng.uniform(8, 50), rng.uniform(8, 50)
            c = int(rng.integers(1, 4))
            anns.append({"id": len(anns) + 1, "image_id": i, "category_id": c, "bbox": [x, y, w, h],
                         "area": w * h, "iscrowd": 0})
            for _ in range(rng.integers(0, 3)):  # jittered hits, some with the wrong class
                j = rng.normal(0, 4, 4)
                res.append({"image_id": i, "category_id": c if rng.random() < 0.8 else int(rng.integers(1, 4)),
                            "bbox": [x + j[0], y + j[1], max(2, w + j[2]), max(2, h + j[3])],
                            "score": float(rng.random())})
        for _ in range(rng.integers(0, 3)):  # false positives
            res.append({"image_id": i, "category_id": int(rng.integers(1, 4)),
                        "bbox": list(rng.uniform(0, 100, 4) + [0, 0, 5, 5]), "score": float(rng.random() * 0.5)})
    gt = {"images": images, "annotations": anns, "categories": [{"id": k, "name": f"c{k}"} for k in (1, 2, 3)]}
    return gt, res


def _coco_stats(gt, res, img_ids=None):
    with contextlib.redirect_stdout(io.StringIO()):
        c = COCO()
        c.dataset = {"info": {}, **gt}
        c.createIndex()
        ev = COCOeval(c, c.loadRes(res), "bbox")
        if img_ids is not None:
            ev.params.imgIds = img_ids
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return ev.stats


def test_identity_sample_and_subset_match_pycocotools():
    gt, res = _synthetic()
    ev, ids = bootstrap.per_image_matches(gt, res)
    stats = _coco_stats(gt, res)
    all_idx = np.arange(len(ids))
    assert bootstrap.pooled_ap(ev, all_idx) == pytest.approx(stats[0], abs=1e-12)
    assert bootstrap.pooled_ap(ev, all_idx, iou_index=[0]) == pytest.approx(stats[1], abs=1e-12)
    assert bootstrap.pooled_ap(ev, all_idx, iou_index=[5]) == pytest.approx(stats[2], abs=1e-12)
    sub = [2, 3, 5, 7, 11]
    stats_sub = _coco_stats(gt, res, img_ids=sub)
    pos = [ids.index(i) for i in sub]
    assert bootstrap.pooled_ap(ev, np.array(pos)) == pytest.approx(stats_sub[0], abs=1e-12)


def test_repeated_images_match_a_dataset_with_duplicated_images():
    gt, res = _synthetic(seed=1)
    ev, ids = bootstrap.per_image_matches(gt, res)
    draw = np.array([0, 0, 3, 5, 5, 5, 8, 11])
    # The same sample as a real dataset: every drawn image a new image id with its own copies.
    images, anns, res2 = [], [], []
    for new_id, p in enumerate(draw, start=1):
        old = ids[p]
        images.append({"id": new_id, "width": 200, "height": 150})
        for a in gt["annotations"]:
            if a["image_id"] == old:
                anns.append({**a, "id": len(anns) + 1, "image_id": new_id})
        res2 += [{**r, "image_id": new_id} for r in res if r["image_id"] == old]
    gt2 = {**gt, "images": images, "annotations": anns}
    assert bootstrap.pooled_ap(ev, draw) == pytest.approx(_coco_stats(gt2, res2)[0], abs=1e-12)


def test_paired_bootstrap_interval():
    gt, res = _synthetic(n_img=20, seed=2)
    worse = [{**r, "score": r["score"] * (0.2 if i % 2 else 1.0)} for i, r in enumerate(res)]
    out = bootstrap.paired_bootstrap(gt, res, res, n_boot=50)
    assert out["delta"] == 0 and out["ci95"] == [0.0, 0.0]
    out = bootstrap.paired_bootstrap(gt, res, worse, n_boot=200, seed=3)
    assert out["ap_a"] == pytest.approx(_coco_stats(gt, res)[0], abs=1e-12)
    assert out["ap_b"] == pytest.approx(_coco_stats(gt, worse)[0], abs=1e-12)
    assert out["ci95"][0] <= out["delta"] <= out["ci95"][1] and out["n_images"] == 20
