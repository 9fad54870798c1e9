"""COCO and VOC readers on small fixture files written by the tests; the training loader."""
import json
import os
import warnings

import cv2
import numpy as np
import pytest

from jaxdet.data import coco, voc


def _write_img(path, h, w, value=128):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    cv2.imwrite(path, np.full((h, w, 3), value, np.uint8))


@pytest.fixture
def coco_files(tmp_path):
    root = tmp_path / "images"
    for name, (h, w) in {"a.png": (40, 60), "b.png": (50, 50), "c.png": (30, 30)}.items():
        _write_img(str(root / name), h, w)
    ann = {
        "images": [{"id": 1, "file_name": "a.png", "width": 60, "height": 40},
                   {"id": 7, "file_name": "b.png", "width": 50, "height": 50},
                   {"id": 3, "file_name": "c.png", "width": 30, "height": 30}],
        "categories": [{"id": 18, "name": "dog"}, {"id": 3, "name": "car"}],
        "annotations": [
            {"id": 1, "image_id": 1, "category_id": 18, "bbox": [10, 5, 20, 10], "iscrowd": 0},
            {"id": 2, "image_id": 1, "category_id": 3, "bbox": [50, 30, 20, 20], "iscrowd": 0},  # clipped
            {"id": 3, "image_id": 7, "category_id": 3, "bbox": [5, 5, 0, 10], "iscrowd": 0},     # no area
            {"id": 4, "image_id": 7, "category_id": 18, "bbox": [1, 2, 3, 4], "iscrowd": 1},     # crowd
        ],
    }
    p = tmp_path / "ann.json"
    p.write_text(json.dumps(ann))
    return str(p), str(root), ann


def test_coco_reader(coco_files):
    path, root, _ = coco_files
    with pytest.warns(UserWarning, match="1 boxes clipped.*1 boxes with no area"):
        ds = coco.load_coco(path, root)
    assert ds.class_names == ("car", "dog") and ds.category_ids == (3, 18)  # sorted by category id
    r = {rec.image_id: rec for rec in ds.records}
    np.testing.assert_allclose(r[1].boxes, [[10, 5, 30, 15], [50, 30, 60, 40]])  # xywh -> xyxy, clipped
    np.testing.assert_array_equal(r[1].labels, [1, 0])
    assert r[7].boxes.shape == (0, 4) and r[7].crowd_boxes.shape == (1, 4)
    assert r[3].boxes.shape == (0, 4)  # images without objects are kept
    gt = coco.dataset_to_coco(ds)
    assert {c["id"] for c in gt["categories"]} == {3, 18}
    assert sum(a["iscrowd"] for a in gt["annotations"]) == 1


def test_coco_reader_errors(coco_files, tmp_path):
    path, root, ann = coco_files
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="cannot parse"):
        coco.load_coco(str(bad), root)
    a2 = json.loads(json.dumps(ann))
    a2["annotations"][0]["category_id"] = 99
    p2 = tmp_path / "unknown.json"
    p2.write_text(json.dumps(a2))
    with pytest.raises(ValueError, match="unknown category_id 99"):
        coco.load_coco(str(p2), root)
    os.remove(os.path.join(root, "b.png"))
    with pytest.raises(FileNotFoundError, match="1 of 3 image files are missing.*b.png"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            coco.load_coco(path, root)
    with pytest.raises(FileNotFoundError, match="annotation file not found"):
        coco.load_coco(str(tmp_path / "nope.json"), root)


def test_missing_images_error_names_the_folder_that_holds_them(tmp_path):
    """The usual slip (the dataset's folder given for its images folder, as jaxhand render-dataset lays
    out DIR/images + DIR/annotations): the error says where every file is."""
    (tmp_path / "images").mkdir()
    (tmp_path / "annotations").mkdir()
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / "images" / name), np.zeros((8, 8, 3), np.uint8))
    ann = {"images": [{"id": 1, "file_name": "a.png", "width": 8, "height": 8},
                      {"id": 2, "file_name": "b.png", "width": 8, "height": 8}],
           "annotations": [], "categories": [{"id": 1, "name": "cube"}]}
    path = tmp_path / "annotations" / "train.json"
    path.write_text(json.dumps(ann))
    want = f"2 of 2 image files are missing under {tmp_path}.*all 2 are under {tmp_path / 'images'}"
    with pytest.raises(FileNotFoundError, match=want):
        coco.load_coco(str(path), str(tmp_path))
    with pytest.raises(FileNotFoundError, match=want):  # found from the annotation file's place too
        coco.load_coco(str(path), str(tmp_path / "elsewhere"))
    assert len(coco.load_coco(str(path), str(tmp_path / "images")).records) == 2
    os.remove(tmp_path / "images" / "b.png")
    with pytest.raises(FileNotFoundError) as e:  # not all there: no hint
        coco.load_coco(str(path), str(tmp_path))
    assert "pass that" not in str(e.value)


def _voc_xml(fname, w, h, objs):
    o = "".join(
        f"<object><name>{n}</name><difficult>{int(d)}</difficult><bndbox><xmin>{b[0]}</xmin><ymin>{b[1]}</ymin>"
        f"<xmax>{b[2]}</xmax><ymax>{b[3]}</ymax></bndbox></object>" for n, b, d in objs)
    return (f"<annotation><filename>{fname}</filename><size><width>{w}</width><height>{h}</height>"
            f"<depth>3</depth></size>{o}</annotation>")


@pytest.fixture
def voc_root(tmp_path):
    root = tmp_path / "VOC2007"
    (root / "Annotations").mkdir(parents=True)
    (root / "ImageSets" / "Main").mkdir(parents=True)
    _write_img(str(root / "JPEGImages" / "000001.jpg"), 40, 50)
    _write_img(str(root / "JPEGImages" / "000002.jpg"), 30, 30)
    (root / "Annotations" / "000001.xml").write_text(_voc_xml("000001.jpg", 50, 40, [
        ("dog", (1, 1, 10, 20), False), ("cat", (5, 5, 60, 30), False), ("dog", (20, 20, 30, 30), True)]))
    (root / "Annotations" / "000002.xml").write_text(_voc_xml("000002.jpg", 30, 30, [
        ("person", (5, 3, 4, 10), False)]))
    (root / "ImageSets" / "Main" / "trainval.txt").write_text("000001\n000002\n")
    return root


def test_voc_reader(voc_root):
    with pytest.warns(UserWarning, match="1 boxes clipped.*1 boxes with no area"):
        ds = voc.load_voc(str(voc_root), "trainval")
    assert ds.class_names == voc.VOC_CLASSES and len(ds) == 2
    r0 = ds.records[0]
    # 1-based inclusive pixels -> continuous xyxy: [xmin - 1, ymin - 1, xmax, ymax]; clipped to width 50
    np.testing.assert_allclose(r0.boxes, [[0, 0, 10, 20], [4, 4, 50, 30]])
    np.testing.assert_array_equal(r0.labels, [voc.VOC_CLASSES.index("dog"), voc.VOC_CLASSES.index("cat")])
    np.testing.assert_allclose(r0.crowd_boxes, [[19, 19, 30, 30]])  # difficult kept apart
    assert ds.records[1].boxes.shape == (0, 4)


def test_voc_reader_errors(voc_root):
    (voc_root / "Annotations" / "000002.xml").write_text("<annotation><size>")
    with pytest.raises(ValueError, match="cannot parse VOC annotation"):
        voc.load_voc(str(voc_root))
    (voc_root / "Annotations" / "000002.xml").write_text(_voc_xml("000002.jpg", 30, 30, [("unicorn", (1, 1, 5, 5), 0)]))
    with pytest.raises(ValueError, match="unknown class name 'unicorn'"):
        voc.load_voc(str(voc_root))
    (voc_root / "Annotations" / "000002.xml").write_text("<annotation><filename>x.jpg</filename></annotation>")
    with pytest.raises(ValueError, match="missing or invalid VOC field"):
        voc.load_voc(str(voc_root))
    with pytest.raises(FileNotFoundError, match="split file"):
        voc.load_voc(str(voc_root), "test")
    (voc_root / "Annotations" / "000002.xml").write_text(_voc_xml("000002.jpg", 30, 30, []))
    os.remove(voc_root / "JPEGImages" / "000002.jpg")
    with pytest.raises(FileNotFoundError, match="image files are missing"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            voc.load_voc(str(voc_root))
