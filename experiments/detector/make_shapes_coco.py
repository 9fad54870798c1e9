"""Generate a synthetic COCO-format detection set of simple shapes (filled rectangles, discs, triangles).

    python experiments/detector/make_shapes_coco.py OUT_DIR --num-images 200 --height 480 --width 640 [--seed 0]

Writes OUT_DIR/images/*.jpg (or .png) and OUT_DIR/annotations.json (COCO: images, annotations with
``bbox`` [x, y, w, h] in pixels, categories). Objects are big, high-contrast shapes on a noisy background,
1 to ``--max-objects`` per image, so a small detector learns them in a few hundred steps. Used by the
training benchmark (jaxdet train on the device) and mirrored by tests/test_train.py.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402

CLASSES = ("rectangle", "disc", "triangle")


def draw_scene(rng, h, w, max_objects=3, classes=CLASSES, min_frac=0.2, max_frac=0.45):
    """One RGB uint8 image and its objects [(class index, x1, y1, x2, y2)]."""
    img = rng.integers(60, 120, (h, w, 3)).astype(np.uint8)
    img = cv2.GaussianBlur(img, (5, 5), 0)
    objs = []
    for _ in range(int(rng.integers(1, max_objects + 1))):
        k = int(rng.integers(0, len(classes)))
        s = int(rng.uniform(min_frac, max_frac) * min(h, w))
        x1 = int(rng.integers(0, w - s))
        y1 = int(rng.integers(0, h - s))
        color = tuple(int(c) for c in rng.integers(150, 256, 3))
        if classes[k] == "rectangle":
            cv2.rectangle(img, (x1, y1), (x1 + s - 1, y1 + s - 1), color, -1)
            box = (x1, y1, x1 + s, y1 + s)
        elif classes[k] == "disc":
            r = s // 2
            cv2.circle(img, (x1 + r, y1 + r), r, color, -1)
            box = (x1, y1, x1 + 2 * r + 1, y1 + 2 * r + 1)
        else:
            pts = np.array([[x1 + s // 2, y1], [x1, y1 + s - 1], [x1 + s - 1, y1 + s - 1]], np.int32)
            cv2.fillPoly(img, [pts], color)
            box = (x1, y1, x1 + s, y1 + s)
        objs.append((k, *box))
    return img, objs


def make_shapes_coco(out_dir, num_images, height, width, *, seed=0, max_objects=3, classes=CLASSES, ext="jpg"):
    """Write the set; returns (annotation path, images dir)."""
    rng = np.random.default_rng(seed)
    img_dir = os.path.join(out_dir, "images")
    os.makedirs(img_dir, exist_ok=True)
    images, anns = [], []
    for i in range(num_images):
        img, objs = draw_scene(rng, height, width, max_objects, classes)
        name = f"{i:06d}.{ext}"
        cv2.imwrite(os.path.join(img_dir, name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        images.append({"id": i + 1, "file_name": name, "width": width, "height": height})
        for k, x1, y1, x2, y2 in objs:
            x2, y2 = min(x2, width), min(y2, height)
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": k + 1,
                         "bbox": [x1, y1, x2 - x1, y2 - y1], "area": (x2 - x1) * (y2 - y1), "iscrowd": 0})
    ann = {"info": {"description": "jaxdet synthetic shapes"}, "images": images, "annotations": anns,
           "categories": [{"id": k + 1, "name": n} for k, n in enumerate(classes)]}
    path = os.path.join(out_dir, "annotations.json")
    with open(path, "w") as f:
        json.dump(ann, f)
    return path, img_dir


def main():
    ap = common.parser(__doc__)
    ap.add_argument("out_dir")
    ap.add_argument("--num-images", type=int, default=200)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--max-objects", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ext", default="jpg")
    a = ap.parse_args()
    path, img_dir = make_shapes_coco(a.out_dir, a.num_images, a.height, a.width, seed=a.seed,
                                     max_objects=a.max_objects, ext=a.ext)
    print(json.dumps({"annotations": path, "images": img_dir, "num_images": a.num_images}))


if __name__ == "__main__":
    main()
