"""Image preprocessing shared by inference (jaxdet.Detector) and training data (jaxdet.data.loader).

Images are RGB NHWC / HWC. ``normalize`` follows torchvision: pixels / 255, minus the ImageNet mean, over
the ImageNet std. ``resize_to_bucket`` rescales like torchvision's GeneralizedRCNNTransform (shorter side
to min_size unless the longer side would pass max_size) and pads bottom/right with zeros (after
normalisation, i.e. the mean colour) into the smallest bucket that holds the result, so that a stream of
mixed sizes compiles once per bucket. Box helpers work on [N,4] xyxy pixels (no +1).
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

IMAGENET_MEAN = np.asarray([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.asarray([0.229, 0.224, 0.225], np.float32)


def check_image(image, name: str = "image") -> np.ndarray:
    """Validate a uint8 RGB [H,W,3] image; returns it as a NumPy array.

    Raises TypeError for a non-array or a dtype other than uint8 (a float array with NaN raises ValueError
    naming the NaN first), ValueError for a wrong rank, channel count or an empty image.
    """
    if not isinstance(image, np.ndarray):
        if hasattr(image, "__array__"):
            image = np.asarray(image)
        else:
            raise TypeError(f"{name}: expected a uint8 [H,W,3] NumPy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        if np.issubdtype(image.dtype, np.floating) and image.size and np.isnan(image).any():
            raise ValueError(f"{name}: contains NaN (and has dtype {image.dtype}; expected uint8 RGB)")
        raise TypeError(f"{name}: dtype {image.dtype}; expected uint8 RGB [H,W,3] (0..255)")
    if image.ndim != 3:
        raise ValueError(f"{name}: shape {image.shape}; expected [H,W,3] (rank 3)")
    if image.shape[2] != 3:
        raise ValueError(f"{name}: {image.shape[2]} channels (shape {image.shape}); expected 3 (RGB)")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"{name}: empty image (shape {image.shape})")
    return image


def normalize(images) -> np.ndarray:
    """uint8 (or float in 0..255) [..., 3] -> float32 (x / 255 - mean) / std."""
    x = np.asarray(images, np.float32)
    if x.shape[-1] != 3:
        raise ValueError(f"normalize: last axis must be 3 (RGB), got shape {x.shape}")
    return (x * np.float32(1 / 255) - IMAGENET_MEAN) / IMAGENET_STD


def resize_scale(h: int, w: int, min_size: int, max_size: int) -> float:
    """torchvision's scale: min_size / shorter side, reduced so the longer side is at most max_size."""
    short, long_ = min(h, w), max(h, w)
    return float(min(min_size / short, max_size / long_))


def resized_hw(h: int, w: int, scale: float) -> tuple[int, int]:
    return max(1, int(round(h * scale))), max(1, int(round(w * scale)))


def choose_bucket(hw: tuple[int, int], buckets: Sequence[tuple[int, int]]) -> tuple[int, int]:
    """Smallest-area bucket (H, W) with H >= h and W >= w. Raises ValueError if none holds hw."""
    fits = [tuple(b) for b in buckets if b[0] >= hw[0] and b[1] >= hw[1]]
    if not fits:
        raise ValueError(f"no shape bucket holds a resized image of {hw}; buckets {list(buckets)} (ModelConfig."
                         f"buckets: set shapes that hold min_size x max_size both ways, or buckets= (empty) for "
                         f"the default buckets of min_size / max_size)")
    return min(fits, key=lambda b: (b[0] * b[1], b))


def resize_to_bucket(image, min_size: int, max_size: int,
                     buckets: Sequence[tuple[int, int]]) -> tuple[np.ndarray, float, tuple[int, int]]:
    """Resize a uint8 RGB [H,W,3] image and pad it into a bucket.

    Returns (padded float32 [Hb,Wb,3] normalized, scale (resized = original * scale), (h, w) valid size of
    the resized image at the top-left). Raises as ``check_image``; ValueError if no bucket fits.
    """
    image = check_image(image)
    h, w = image.shape[:2]
    scale = resize_scale(h, w, min_size, max_size)
    nh, nw = resized_hw(h, w, scale)
    bh, bw = choose_bucket((nh, nw), buckets)
    resized = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR) if (nh, nw) != (h, w) else image
    out = np.zeros((bh, bw, 3), np.float32)
    out[:nh, :nw] = normalize(resized)
    return out, scale, (nh, nw)


def scale_boxes(boxes, scale: float) -> np.ndarray:
    """[N,4] boxes times ``scale`` (original -> resized pixels; use 1/scale for the way back)."""
    b = np.asarray(boxes, np.float32)
    if b.ndim != 2 or b.shape[-1] != 4:
        raise ValueError(f"boxes must be [N,4], got shape {b.shape}")
    return b * np.float32(scale)


def unscale_boxes(boxes, scale: float, original_hw: tuple[int, int]) -> np.ndarray:
    """Resized-image boxes back to original pixels, clipped to the original image."""
    b = scale_boxes(boxes, 1.0 / scale)
    h, w = original_hw
    b[:, 0::2] = np.clip(b[:, 0::2], 0, w)
    b[:, 1::2] = np.clip(b[:, 1::2], 0, h)
    return b


def hflip_image(image: np.ndarray) -> np.ndarray:
    """Mirror an [H,W,C] image left-right."""
    return np.ascontiguousarray(np.asarray(image)[:, ::-1])


def hflip_boxes(boxes, width: float) -> np.ndarray:
    """Mirror [N,4] xyxy boxes in an image of ``width`` pixels: x -> width - x."""
    b = np.asarray(boxes, np.float32)
    if b.ndim != 2 or b.shape[-1] != 4:
        raise ValueError(f"boxes must be [N,4], got shape {b.shape}")
    out = b.copy()
    out[:, 0] = width - b[:, 2]
    out[:, 2] = width - b[:, 0]
    return out
