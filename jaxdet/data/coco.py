"""COCO-format annotation reader and the dataset records shared by every reader.

A dataset is a :class:`DetectionDataset`: class names in contiguous label order (``0..K-1``, background not
included) and one :class:`ImageRecord` per image with boxes ``[N, 4]`` float32 xyxy pixels (no +1) and int32
labels. COCO's ``bbox`` is ``[x, y, w, h]`` in pixels; ``iscrowd`` regions are kept apart (``crowd_boxes``),
never used as training targets, and marked crowd when the dataset is turned back into COCO ground truth.

Bad data fails early: unreadable or malformed JSON, unknown category ids and images of zero (or negative)
width or height raise ``ValueError`` naming the file and the annotation or image; missing image files raise ``FileNotFoundError`` listing them. Boxes reaching outside
the image are clipped to it and boxes with no area (after clipping) dropped; both are counted in one
``warnings.warn`` per file.
"""
from __future__ import annotations

import dataclasses
import json
import os
import warnings

import numpy as np

__all__ = ["ImageRecord", "DetectionDataset", "load_coco", "dataset_to_coco", "clean_boxes"]


@dataclasses.dataclass
class ImageRecord:
    """One image of a detection dataset.

    Attributes:
      path: image file path.
      width, height: image size in pixels (from the annotations).
      boxes: float32 [N, 4] xyxy pixels, clipped to the image, positive area.
      labels: int32 [N] contiguous class labels 0..K-1.
      image_id: the dataset's image id (int).
      crowd_boxes: float32 [M, 4] crowd / difficult regions (evaluation ignores detections on them).
      crowd_labels: int32 [M].
    """

    path: str
    width: int
    height: int
    boxes: np.ndarray
    labels: np.ndarray
    image_id: int
    crowd_boxes: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 4), np.float32))
    crowd_labels: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0,), np.int32))


@dataclasses.dataclass
class DetectionDataset:
    """Images plus class names (label ``i`` is ``class_names[i]``); ``category_ids[i]`` is the source id."""

    records: list[ImageRecord]
    class_names: tuple[str, ...]
    category_ids: tuple[int, ...]
    source: str = ""

    def __len__(self):
        return len(self.records)

    @property
    def num_classes(self) -> int:
        return len(self.class_names)


def clean_boxes(boxes: np.ndarray, width: float, height: float) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Clip xyxy boxes to ``[0, width] x [0, height]`` and drop those with no area.

    Args:
      boxes: float [N, 4] xyxy pixels (may be NaN, inverted or outside the image).

    Returns:
      (clipped float32 [M, 4], keep bool [N], number clipped, number dropped). NaN boxes are dropped.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    finite = np.all(np.isfinite(boxes), axis=1)
    b = np.where(finite[:, None], boxes, 0.0)
    c = b.copy()
    c[:, 0::2] = np.clip(b[:, 0::2], 0.0, width)
    c[:, 1::2] = np.clip(b[:, 1::2], 0.0, height)
    keep = finite & (c[:, 2] > c[:, 0]) & (c[:, 3] > c[:, 1])
    clipped = int(np.sum(keep & np.any(c != b, axis=1)))
    return c[keep].astype(np.float32), keep, clipped, int(np.sum(~keep))


def _read_json(path):
    try:
        with open(path, "rb") as f:
            return json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"annotation file not found: {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"cannot parse COCO annotation file {path}: {e}") from None


def load_coco(
    ann_path: str,
    images_root: str,
    *,
    check_files: bool = True,
    class_names: tuple[str, ...] | None = None,
) -> DetectionDataset:
    """Read a COCO-format ``instances_*.json``.

    Args:
      ann_path: annotation JSON path.
      images_root: directory the images' ``file_name`` is relative to.
      check_files: raise if any image file is missing (on by default: fail before training, not during).
      class_names: optional required class order (e.g. the training set's, when reading a validation set);
        categories are matched by name and a category outside it raises.

    Returns:
      :class:`DetectionDataset`; labels follow the categories sorted by id (or ``class_names``).

    Raises:
      FileNotFoundError: annotation file or image files missing.
      ValueError: unreadable JSON, missing keys, an image whose width or height is not positive, an annotation
        with an unknown category id or image id, a malformed bbox, or a category not in ``class_names``.
    """
    data = _read_json(ann_path)
    if not isinstance(data, dict) or "images" not in data or "categories" not in data:
        raise ValueError(f"{ann_path}: not a COCO detection file (needs 'images' and 'categories' lists)")
    cats = sorted(data["categories"], key=lambda c: int(c["id"]))
    if class_names is None:
        names = tuple(str(c["name"]) for c in cats)
        cat_ids = tuple(int(c["id"]) for c in cats)
    else:
        names = tuple(class_names)
        by_name = {str(c["name"]): int(c["id"]) for c in cats}
        extra = sorted(set(by_name) - set(names))
        if extra:
            raise ValueError(f"{ann_path}: categories {extra} are not among the model's classes {list(names)}")
        cat_ids = tuple(by_name.get(n, -1) for n in names)
    label_of = {cid: i for i, cid in enumerate(cat_ids) if cid >= 0}

    images = _image_entries(data["images"], ann_path)
    per_image = {iid: ([], [], [], []) for iid in images}
    n_clipped = n_dropped = 0
    for ann in data.get("annotations", []):
        aid = ann.get("id", "?")
        try:
            iid = int(ann["image_id"])
            cid = int(ann["category_id"])
            x, y, w, h = (float(v) for v in ann["bbox"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{ann_path}: annotation {aid} is malformed ({e!r}); needs image_id, "
                             f"category_id and bbox [x, y, w, h]") from None
        if cid not in label_of:
            raise ValueError(f"{ann_path}: annotation {aid} has unknown category_id {cid} "
                             f"(known: {sorted(label_of)})")
        if iid not in images:
            raise ValueError(f"{ann_path}: annotation {aid} refers to unknown image_id {iid}")
        _, width, height = images[iid]
        box, keep, c, d = clean_boxes(np.array([[x, y, x + w, y + h]]), width, height)
        n_clipped += c
        n_dropped += d
        if not keep[0]:
            continue
        lists = per_image[iid]
        if ann.get("iscrowd", 0):
            lists[2].append(box[0])
            lists[3].append(label_of[cid])
        else:
            lists[0].append(box[0])
            lists[1].append(label_of[cid])
    if n_clipped or n_dropped:
        warnings.warn(f"{ann_path}: {n_clipped} boxes clipped to their image, {n_dropped} boxes with no area "
                      f"(or NaN) dropped", stacklevel=2)

    records = []
    missing = []
    for iid, (fname, width, height) in images.items():
        path = os.path.join(images_root, fname)
        if check_files and not os.path.isfile(path):
            missing.append(path)
        b, l, cb, cl = per_image[iid]
        records.append(ImageRecord(
            path=path, width=width, height=height,
            boxes=np.asarray(b, np.float32).reshape(-1, 4), labels=np.asarray(l, np.int32).reshape(-1),
            image_id=iid,
            crowd_boxes=np.asarray(cb, np.float32).reshape(-1, 4), crowd_labels=np.asarray(cl, np.int32).reshape(-1),
        ))
    if missing:
        shown = ", ".join(missing[:5])
        hint = _images_root_hint(images_root, ann_path, [f for f, _, _ in images.values()])
        raise FileNotFoundError(f"{ann_path}: {len(missing)} of {len(images)} image files are missing under "
                                f"{images_root}: {shown}{' ...' if len(missing) > 5 else ''}{hint}")
    return DetectionDataset(records, names, cat_ids, source=str(ann_path))


def _image_entries(entries, ann_path) -> dict[int, tuple[str, int, int]]:
    """``{image id: (file_name, width, height)}`` of a COCO ``images`` list. Raises ValueError naming the entry
    for a missing field or a width or height that is not positive (it would divide by zero in the loader)."""
    images = {}
    for im in entries:
        try:
            iid, fname, width, height = int(im["id"]), str(im["file_name"]), int(im["width"]), int(im["height"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{ann_path}: image entry {im!r} lacks id/file_name/width/height ({e})") from None
        if width <= 0 or height <= 0:
            raise ValueError(f"{ann_path}: image {iid} ({fname}) has size {width} x {height}; width and height "
                             f"must be positive pixel counts")
        images[iid] = (fname, width, height)
    return images


def _images_root_hint(images_root, ann_path, fnames) -> str:
    """The tail of a missing-images error naming the folder to pass instead, when a usual place for the images
    (a subfolder ``images``, ``JPEGImages``, ``train2017`` or ``val2017`` of the given root or of the annotation
    file's dataset folder) holds every file; else "". The common slip: the dataset's folder given for its
    images folder (``jaxhand render-dataset`` writes DIR/images and DIR/annotations)."""
    roots = [str(images_root)] + [os.path.dirname(os.path.dirname(os.path.abspath(ann_path)))]
    seen = set()
    for root in roots:
        for sub in ("images", "JPEGImages", "train2017", "val2017"):
            cand = os.path.join(root, sub)
            if cand in seen or os.path.abspath(cand) == os.path.abspath(images_root) or not os.path.isdir(cand):
                continue
            seen.add(cand)
            if all(os.path.isfile(os.path.join(cand, f)) for f in fnames):
                return f"; all {len(fnames)} are under {cand}: pass that as the images root (--images-root)"
    return ""


def dataset_to_coco(ds: DetectionDataset) -> dict:
    """COCO ground-truth dict (``images``, ``annotations``, ``categories``) of a dataset, for pycocotools.

    Category ids are ``ds.category_ids`` where known (>= 0), else ``label + 1``. Crowd / difficult regions
    become ``iscrowd: 1`` annotations (pycocotools ignores detections matched to them).
    """
    cat_ids = [cid if cid >= 0 else i + 1 for i, cid in enumerate(ds.category_ids)]
    images, anns = [], []
    aid = 1
    for r in ds.records:
        images.append({"id": int(r.image_id), "file_name": os.path.basename(r.path),
                       "width": int(r.width), "height": int(r.height)})
        for boxes, labels, crowd in ((r.boxes, r.labels, 0), (r.crowd_boxes, r.crowd_labels, 1)):
            for b, lab in zip(np.asarray(boxes, np.float64), np.asarray(labels)):
                w, h = float(b[2] - b[0]), float(b[3] - b[1])
                anns.append({"id": aid, "image_id": int(r.image_id), "category_id": int(cat_ids[int(lab)]),
                             "bbox": [float(b[0]), float(b[1]), w, h], "area": w * h, "iscrowd": crowd})
                aid += 1
    cats = [{"id": int(c), "name": n} for c, n in zip(cat_ids, ds.class_names)]
    # pycocotools' loadRes copies 'info' unconditionally.
    return {"info": {"description": f"jaxdet ground truth of {ds.source or 'a dataset'}"}, "images": images,
            "annotations": anns, "categories": cats}
