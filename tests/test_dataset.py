"""jaxhand.perception.dataset and ``python -m jaxhand render-dataset``: COCO files that pycocotools and jaxdet's reader
load, boxes that match the objects (checked against the objects' 3D geometry projected with the saved
camera, and the saved depth), deterministic output independent of the worker count."""
import json
import math
import os

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO

from jaxhand.world import camera as C
from jaxhand.app import cli
from jaxhand.perception import dataset
from jaxhand.world.objects import CLASSES, ObjectSpec, object_half_extents

H, W, N = 96, 128, 6


@pytest.fixture(scope="module")
def ds_dir(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("ds"))
    cfg = dataset.DatasetConfig(n=N, seed=3, height=H, width=W, min_area=8)
    summary = dataset.render_dataset(out, cfg, workers=1, progress=False)
    return out, cfg, summary


def _cocos(out):
    return {s: COCO(os.path.join(out, "annotations", f"{s}.json")) for s in dataset.SPLITS}


def test_splits_load_in_pycocotools(ds_dir):
    out, cfg, summary = ds_dir
    cocos = _cocos(out)
    ids = [set(c.getImgIds()) for c in cocos.values()]
    assert sum(len(i) for i in ids) == N and len(set.union(*ids)) == N
    assert all(len(i) >= 1 for i in ids)
    for s, c in cocos.items():
        assert [c.cats[k]["name"] for k in sorted(c.cats)] == list(CLASSES)
        assert summary["splits"][s] == {"images": len(c.getImgIds()), "annotations": len(c.getAnnIds())}
    assert sum(len(c.getAnnIds()) for c in cocos.values()) >= N  # scenes hold 2-6 objects


def test_boxes_match_objects(ds_dir):
    out, cfg, _ = ds_dir
    n_checked = 0
    for c in _cocos(out).values():
        for img in c.loadImgs(c.getImgIds()):
            rgb = cv2.imread(os.path.join(out, "images", img["file_name"]))
            assert rgb.shape == (H, W, 3)
            with open(os.path.join(out, img["camera_file"])) as f:
                cam = json.load(f)
            intr = C.Intrinsics.from_dict(cam["intrinsics"])
            T = np.asarray(cam["T_world_cam"])
            depth = dataset.load_depth(os.path.join(out, img["depth_file"]))
            assert depth.shape == (H, W) and depth.dtype == np.float32
            pts, valid = C.depth_to_points(depth, intr, T)
            anns = c.loadAnns(c.getAnnIds(imgIds=[img["id"]]))
            objs = cam["objects"]
            assert sum(o["annotated"] for o in objs) == len(anns)
            for o in objs:
                assert o["annotated"] == (o["visible_area"] >= cfg.min_area)
            for a in anns:
                o = objs[a["object_index"]]
                assert a["category_id"] == CLASSES.index(o["kind"]) + 1 == o["category_id"]
                assert a["iscrowd"] == 0
                x, y, w, h = a["bbox"]
                assert 0 <= x and 0 <= y and x + w <= W and y + h <= H and w > 0 and h > 0
                assert a["area"] == o["visible_area"] <= w * h
                # The RLE mask agrees with bbox and area (pycocotools' own decoding).
                rle = {"size": a["segmentation"]["size"], "counts": a["segmentation"]["counts"].encode()}
                assert mask_utils.area(rle) == a["area"]
                np.testing.assert_allclose(mask_utils.toBbox(rle), a["bbox"])
                mask = mask_utils.decode(rle).astype(bool)
                # Geometry: the 8 corners of the object's (visual) bounding box, projected with the saved
                # camera, enclose the annotated box.
                spec = ObjectSpec(o["kind"], tuple(o["size"]))
                e = object_half_extents(spec, visual=True)
                cy, sy = math.cos(o["yaw"]), math.sin(o["yaw"])
                R = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
                corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * e
                world = np.asarray(o["position"]) + corners @ R.T
                uv, z = C.project(C.transform_points(C.invert_pose(T), world), intr)
                assert np.all(z > 0)
                assert uv[:, 0].min() - 1 <= x and x + w <= uv[:, 0].max() + 1
                assert uv[:, 1].min() - 1 <= y and y + h <= uv[:, 1].max() + 1
                # Depth: the masked pixels unproject onto the object (within its bounding sphere + the
                # millimetre quantization of the 16-bit depth).
                assert valid[mask].all()
                d = np.linalg.norm(pts[mask] - np.asarray(o["position"]), axis=1)
                assert d.max() < np.linalg.norm(e) + 4e-3
                n_checked += 1
    assert n_checked >= N


def test_jaxdet_reader_reads_the_splits(ds_dir):
    from jaxdet.data.coco import load_coco

    out, _, _ = ds_dir
    for s in dataset.SPLITS:
        ds = load_coco(os.path.join(out, "annotations", f"{s}.json"), os.path.join(out, "images"))
        assert ds.class_names == CLASSES
        c = COCO(os.path.join(out, "annotations", f"{s}.json"))
        for r in ds.records:
            anns = c.loadAnns(c.getAnnIds(imgIds=[r.image_id]))
            ref = np.array([[a["bbox"][0], a["bbox"][1], a["bbox"][0] + a["bbox"][2], a["bbox"][1] + a["bbox"][3]]
                            for a in anns], np.float32).reshape(-1, 4)
            np.testing.assert_allclose(r.boxes, ref)


def test_cli_with_workers_is_deterministic(ds_dir, tmp_path, capsys):
    out, cfg, _ = ds_dir
    out2 = str(tmp_path / "ds2")
    rc = cli.main(["render-dataset", "--out", out2, "--n", str(N), "--seed", "3", "--height", str(H),
                   "--width", str(W), "--workers", "2", "--min-area", "8", "--sensor", "ideal", "--quiet"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["n"] == N
    for s in dataset.SPLITS:
        with open(os.path.join(out, "annotations", f"{s}.json")) as f1, \
                open(os.path.join(out2, "annotations", f"{s}.json")) as f2:
            assert json.load(f1) == json.load(f2)
    for i in range(N):
        a = cv2.imread(os.path.join(out, "images", f"{i:06d}.png"))
        b = cv2.imread(os.path.join(out2, "images", f"{i:06d}.png"))
        np.testing.assert_array_equal(a, b)
    # Bad arguments: an error message and exit code 2, no traceback.
    assert cli.main(["render-dataset", "--out", out2, "--n", "0", "--quiet"]) == 2
    assert "n must be a positive integer" in capsys.readouterr().err


def test_depth_formats_and_config_errors(tmp_path):
    cfg = dataset.DatasetConfig(n=1, seed=0, height=32, width=40, depth_format="npy")
    dataset.render_dataset(str(tmp_path), cfg, progress=False)
    d = dataset.load_depth(str(tmp_path / "depth" / "000000.npy"))
    assert d.shape == (32, 40) and d.dtype == np.float32 and d.max() > 0.3
    with pytest.raises(ValueError, match="depth_format"):
        dataset.DatasetConfig(depth_format="exr").validate()
    with pytest.raises(ValueError, match="split_fractions"):
        dataset.DatasetConfig(split_fractions=(0.5, 0.2, 0.2)).validate()
    with pytest.raises(ValueError, match="workers"):
        dataset.render_dataset(str(tmp_path), cfg, workers=0)
    with pytest.raises(ValueError, match="unknown depth file"):
        dataset.load_depth(str(tmp_path / "meta.json"))


def test_confine_to_projection_removes_stray_labels_only():
    """A label outside its object's projected box (what a multisampled ID render can leave at another
    object's edge) becomes background; labels inside, other objects' and negative labels stay."""
    seg = np.full((20, 30), -1, np.int32)
    seg[5:10, 5:12] = 0            # object 0, inside its box
    seg[2:4, 20:25] = 1            # object 1, inside its box
    seg[15, 25] = 0                # a stray label 0, far outside box 0
    seg[10, 12] = 0                # touching box 0's edge: within the one-pixel margin
    seg[18, 2] = -2                # the hand
    proj = np.array([[5.2, 5.1, 11.9, 9.8], [19.5, 1.5, 25.5, 4.5], [np.nan] * 4])
    out = dataset.confine_to_projection(seg, proj)
    expect = seg.copy()
    expect[15, 25] = -1
    np.testing.assert_array_equal(out, expect)
    assert seg[15, 25] == 0  # input untouched
    out0 = dataset.confine_to_projection(seg, proj, margin=0.0)
    assert out0[10, 12] == -1 and out0[9, 11] == 0


def test_camera_files_hold_projected_boxes_that_bound_the_annotations(ds_dir):
    out, _, _ = ds_dir
    for c in _cocos(out).values():
        for img in c.loadImgs(c.getImgIds()):
            with open(os.path.join(out, img["camera_file"])) as f:
                objs = json.load(f)["objects"]
            for a in c.loadAnns(c.getAnnIds(imgIds=[img["id"]])):
                p = np.asarray(objs[a["object_index"]]["projected_bbox_xyxy"])
                assert objs[a["object_index"]]["stray_pixels"] == 0  # this machine's OpenGL leaves none
                x, y, w, h = a["bbox"]
                assert p[0] - 1 <= x and p[1] - 1 <= y and x + w <= p[2] + 1 and y + h <= p[3] + 1
