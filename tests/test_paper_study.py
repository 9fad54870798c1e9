"""experiments/paper: the benchmark's subsets (against a direct reading of their definitions), every Table 4
variant's recipe as a valid training config that differs from the paper variant only where its row says,
and the report's verdict rule."""
import numpy as np
import pytest

from experiments.paper import benchmark, report, study
from jaxdet.train_config import apply_overrides, default_config


def _coco(images):
    out = {"images": [], "annotations": []}
    for iid, boxes in images.items():
        out["images"].append({"id": iid})
        for b in boxes:
            out["annotations"].append({"image_id": iid, "bbox": list(b), "area": float(b[2] * b[3])})
    return out


def test_subsets():
    coco = _coco({
        1: [(0, 0, 40, 40), (30, 30, 40, 40)],      # overlap 100 / (1600 + 1600 - 100) = 0.032: not dense
        2: [(0, 0, 40, 40), (20, 0, 40, 40)],       # IoU 800 / 2400 = 0.33: dense
        3: [(0, 0, 31, 33)],                        # area 1023 < 32^2: small
        4: [(0, 0, 32, 32), (100, 100, 50, 50)],    # area exactly 32^2: not small; disjoint: not dense
    })
    ids = benchmark.subset_image_ids(coco)
    assert ids == {"all": [1, 2, 3, 4], "dense": [2], "small": [3]}


@pytest.mark.parametrize("scale", sorted(study.RECIPES))
def test_variants_are_valid_configs_that_differ_where_their_row_says(scale):
    def model(v):
        preset, sets = study.train_overrides(v, 1, scale)
        cfg = apply_overrides(default_config(preset), sets)
        assert cfg.seed == 1 and cfg.batch_size == study.RECIPES[scale]["batch_size"]
        return cfg.model.to_dict()

    ref = model(study.PAPER_VARIANT)
    assert ref["features"] == "c4c5" and ref["fusion_stride"] == 8 and ref["head"] == "2fc"
    assert ref["rpn_post_nms_top_n_train"] == 2000
    expect = {"c4_2fc": {"features": "c4", "fusion_stride": 16}, "c5_2fc": {"features": "c5", "fusion_stride": 16},
              "c4c5_2fc_s16": {"fusion_stride": 16}, "c4c5_1fc_s8": {"head": "1fc"},
              "c4c5_fullyconv_s8": {"head": "fullyconv"},
              "c4c5_2fc_s8_half_width": {"width": ref["width"] / 2},
              "c4c5_2fc_s8_no_conv5_3": {"drop_convs": ["conv5_3"]}}
    assert set(expect) | {study.PAPER_VARIANT} == set(study.VARIANTS)
    for v, diff in expect.items():
        m = model(v)
        assert {k: m[k] for k in m if m[k] != ref[k]} == diff, v


def test_verdict_rule():
    assert report._verdict([0.5, 0.52, 0.51], [0.4, 0.41, 0.39])[0] == "holds"
    assert report._verdict([0.4, 0.41, 0.39], [0.5, 0.52, 0.51])[0] == "does not hold"
    assert report._verdict([0.5, 0.4, 0.6], [0.45, 0.55, 0.5])[0] == "cannot tell"
    v, d, se = report._verdict([0.5, 0.52, 0.51], [0.4, 0.41, 0.39])
    assert d == pytest.approx(0.11) and se == pytest.approx(np.sqrt(1e-4 / 3 + 1e-4 / 3))
    assert report._verdict([0.5], [0.4])[0].startswith("cannot tell")


def test_paired_verdict_uses_per_seed_differences():
    # The same three models under two test settings: seeds differ by 0.1, the settings by 0.01 on each seed.
    a, b = [0.5, 0.6, 0.7], [0.49, 0.59, 0.69]
    assert report._verdict(a, b)[0] == "cannot tell"          # unpaired: the seed spread swamps the difference
    v, d, se = report._paired_verdict(a, b)
    assert v == "holds" and abs(d - 0.01) < 1e-12 and se < 1e-12
    assert report._paired_verdict(b, a)[0] == "does not hold"
    v, d, se = report._paired_verdict([0.61, 0.62, 0.60], [0.60, 0.615, 0.59])
    diffs = [0.01, 0.005, 0.01]                                 # by hand: mean, sample sd / sqrt(3)
    mean = sum(diffs) / 3
    sd = (sum((x - mean) ** 2 for x in diffs) / 2) ** 0.5
    assert v == "holds" and abs(d - mean) < 1e-12 and abs(se - sd / 3 ** 0.5) < 1e-12
    assert report._paired_verdict([0.6, 0.6, 0.6], [0.61, 0.59, 0.6])[0] == "cannot tell"
    assert report._paired_verdict([0.5], [0.4])[0].startswith("cannot tell")


def test_compare_annotations_against_numpy_masks():
    """Two renders' labels of one object: box difference, area difference and mask IoU equal a NumPy count
    of the masks' pixels; an object labelled in one render only is named."""
    from pycocotools import mask as M

    from experiments.paper import compare_annotations as C

    a = np.zeros((20, 30), np.uint8)
    a[4:10, 5:15] = 1
    b = a.copy()
    b[10, 5:8] = 1                      # three more edge pixels, one row lower

    def ann(m, k):
        rle = M.encode(np.asfortranarray(m))
        rle["counts"] = rle["counts"].decode()
        ys, xs = np.nonzero(m)
        box = [float(xs.min()), float(ys.min()), float(xs.max() - xs.min() + 1), float(ys.max() - ys.min() + 1)]
        return {"object_index": k, "bbox": box, "area": float(m.sum()), "segmentation": rle}

    res = C.compare({"0.png": {0: ann(a, 0), 1: ann(a, 1)}}, {"0.png": {0: ann(b, 0)}, "1.png": {}})
    assert res["images"] == 1 and res["objects"] == 1
    assert res["objects_in_one_render_only"] == [{"file": "0.png", "object_index": 1, "in": "a"}]
    assert res["box_max_abs_diff_px"]["max"] == 1.0                     # the box grew by one row
    assert res["area_rel_diff"]["max"] == pytest.approx(3 / 63)
    assert res["mask_iou"]["min"] == pytest.approx((a & b).sum() / (a | b).sum())
    with pytest.raises(ValueError, match="share no image"):
        C.compare({"0.png": {}}, {"1.png": {}})
