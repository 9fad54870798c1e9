"""PASCAL VOC reader (``Annotations/*.xml``, ``JPEGImages/``, ``ImageSets/Main/<split>.txt``).

VOC boxes are 1-based inclusive pixel indices; a box covering pixels ``xmin..xmax`` becomes the continuous
xyxy box ``[xmin - 1, ymin - 1, xmax, ymax]`` (no +1 convention, as everywhere in jaxdet). Objects marked
``difficult`` are kept apart as ``crowd_boxes``: not trained on, and ignored by the VOC metric (neither true
nor false positives), as in the VOC devkit.

Errors: a missing split file, annotation or image raises ``FileNotFoundError``; unreadable XML, a missing
size/bndbox field or an unknown class name raises ``ValueError`` naming the file. Out-of-image boxes are
clipped, empty ones dropped, both counted in one warning.
"""
from __future__ import annotations

import os
import warnings
import xml.etree.ElementTree as ET

import numpy as np

from jaxdet.data.coco import DetectionDataset, ImageRecord, clean_boxes

__all__ = ["VOC_CLASSES", "load_voc", "parse_voc_xml"]

VOC_CLASSES = (
    "aeroplane", "bicycle", "bird", "boat", "bottle", "bus", "car", "cat", "chair", "cow", "diningtable",
    "dog", "horse", "motorbike", "person", "pottedplant", "sheep", "sofa", "train", "tvmonitor",
)


def parse_voc_xml(path: str) -> dict:
    """Parse one VOC annotation file.

    Returns:
      dict ``filename`` (str), ``width``, ``height`` (int), ``objects``: list of
      ``(name, [xmin-1, ymin-1, xmax, ymax] float, difficult bool)``.

    Raises:
      FileNotFoundError: no such file. ValueError: unparsable XML, a missing/invalid field or a size that is
      not positive.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"VOC annotation not found: {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ValueError(f"cannot parse VOC annotation {path}: {e}") from None
    try:
        size = root.find("size")
        width = int(float(size.find("width").text))
        height = int(float(size.find("height").text))
        filename = root.findtext("filename", default="").strip()
        objects = []
        for obj in root.iter("object"):
            name = obj.find("name").text.strip()
            bb = obj.find("bndbox")
            xmin, ymin, xmax, ymax = (float(bb.find(k).text) for k in ("xmin", "ymin", "xmax", "ymax"))
            difficult = int(float(obj.findtext("difficult", default="0") or 0)) == 1
            objects.append((name, [xmin - 1.0, ymin - 1.0, xmax, ymax], difficult))
    except (AttributeError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: missing or invalid VOC field (size/width/height, object/name, "
                         f"bndbox/xmin..ymax): {e}") from None
    if width <= 0 or height <= 0:
        raise ValueError(f"{path}: image size {width} x {height}; width and height must be positive")
    return {"filename": filename, "width": width, "height": height, "objects": objects}


def load_voc(
    root: str,
    split: str = "trainval",
    *,
    class_names: tuple[str, ...] = VOC_CLASSES,
    check_files: bool = True,
) -> DetectionDataset:
    """Read a VOC-layout directory (e.g. ``VOCdevkit/VOC2007``).

    Args:
      root: directory holding ``Annotations``, ``JPEGImages`` and ``ImageSets/Main``.
      split: image set name (``ImageSets/Main/<split>.txt``); if that file is absent and ``split`` is
        ``"all"``, every ``Annotations/*.xml`` is read (sorted).
      class_names: label order; an object whose name is not in it raises.
      check_files: raise if image files are missing.

    Returns:
      :class:`DetectionDataset`; image ids are the running index in the split (stable for evaluation).

    Raises:
      FileNotFoundError, ValueError: see the module docstring.
    """
    ann_dir = os.path.join(root, "Annotations")
    split_file = os.path.join(root, "ImageSets", "Main", f"{split}.txt")
    if os.path.isfile(split_file):
        with open(split_file) as f:
            ids = [ln.strip().split()[0] for ln in f if ln.strip()]
    elif split == "all" and os.path.isdir(ann_dir):
        ids = sorted(os.path.splitext(n)[0] for n in os.listdir(ann_dir) if n.endswith(".xml"))
    else:
        raise FileNotFoundError(f"VOC split file not found: {split_file}")
    label_of = {n: i for i, n in enumerate(class_names)}
    records, missing = [], []
    n_clipped = n_dropped = 0
    for idx, name in enumerate(ids):
        xml_path = os.path.join(ann_dir, f"{name}.xml")
        a = parse_voc_xml(xml_path)
        boxes, labels, diff = [], [], []
        for cname, box, difficult in a["objects"]:
            if cname not in label_of:
                raise ValueError(f"{xml_path}: unknown class name {cname!r} (known: {list(class_names)})")
            boxes.append(box)
            labels.append(label_of[cname])
            diff.append(difficult)
        b, keep, c, d = clean_boxes(np.asarray(boxes, np.float64).reshape(-1, 4), a["width"], a["height"])
        n_clipped += c
        n_dropped += d
        lab = np.asarray(labels, np.int32).reshape(-1)[keep]
        dif = np.asarray(diff, bool).reshape(-1)[keep]
        img_path = os.path.join(root, "JPEGImages", a["filename"] or f"{name}.jpg")
        if check_files and not os.path.isfile(img_path):
            missing.append(img_path)
        records.append(ImageRecord(
            path=img_path, width=a["width"], height=a["height"],
            boxes=b[~dif].reshape(-1, 4), labels=lab[~dif], image_id=idx,
            crowd_boxes=b[dif].reshape(-1, 4), crowd_labels=lab[dif],
        ))
    if n_clipped or n_dropped:
        warnings.warn(f"{root} ({split}): {n_clipped} boxes clipped to their image, {n_dropped} boxes with no "
                      f"area dropped", stacklevel=2)
    if missing:
        raise FileNotFoundError(f"{root}: {len(missing)} of {len(ids)} image files are missing: "
                                f"{', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}")
    return DetectionDataset(records, tuple(class_names), tuple(-1 for _ in class_names), source=f"voc:{root}:{split}")
