"""Draw detections on an image with OpenCV (boxes, class name and score), like the seed's Figures 6 to 8."""
from __future__ import annotations

import colorsys
from typing import Sequence

import cv2
import numpy as np


def class_color(label: int) -> tuple[int, int, int]:
    """A stable, well-separated RGB colour per class (golden-ratio hue steps)."""
    h = (int(label) * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(h, 0.85, 0.95)
    return int(r * 255), int(g * 255), int(b * 255)


def draw_detections(image_uint8, boxes, scores, labels, class_names: Sequence[str], *,
                    score_threshold: float = 0.0, thickness: int | None = None) -> np.ndarray:
    """Return a copy of ``image_uint8`` (uint8 [H,W,3], any channel order: colours are RGB triples) with
    each box (xyxy pixels, [N,4]) drawn in its class colour and labelled "name score".

    scores [N], labels [N] int (0..K-1 indexing class_names). Detections below score_threshold are skipped.
    Raises TypeError for a non-uint8 image, ValueError for inconsistent lengths or an out-of-range label.
    """
    from jaxdet.data.transforms import check_image

    img = check_image(image_uint8).copy()
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4) if np.size(boxes) else np.zeros((0, 4), np.float32)
    scores = np.asarray(scores, np.float32).reshape(-1)
    labels = np.asarray(labels).reshape(-1).astype(np.int64)
    if not (len(boxes) == len(scores) == len(labels)):
        raise ValueError(f"draw_detections: {len(boxes)} boxes, {len(scores)} scores, {len(labels)} labels")
    if len(labels) and (labels.min() < 0 or labels.max() >= len(class_names)):
        raise ValueError(f"draw_detections: labels outside 0..{len(class_names) - 1}")
    h, w = img.shape[:2]
    t = thickness or max(1, int(round(min(h, w) / 300)))
    font_scale = max(0.35, min(h, w) / 1000)
    for box, s, k in zip(boxes, scores, labels):
        if s < score_threshold or not np.all(np.isfinite(box)):
            continue
        x1, y1, x2, y2 = (int(round(v)) for v in np.clip(box, 0, [w - 1, h - 1, w - 1, h - 1]))
        color = class_color(k)
        cv2.rectangle(img, (x1, y1), (x2, y2), color, t)
        text = f"{class_names[k]} {s:.2f}"
        (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, font_scale, 1)
        ty = y1 - 2 if y1 - th - base - 2 >= 0 else y1 + th + base + 2
        cv2.rectangle(img, (x1, ty - th - base), (min(w - 1, x1 + tw + 2), ty + base - 2), color, -1)
        cv2.putText(img, text, (x1 + 1, ty - base + 1), cv2.FONT_HERSHEY_SIMPLEX, font_scale, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return img
