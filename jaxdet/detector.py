"""Inference front end: uint8 RGB images of any size in, detections in original pixel coordinates out.

    det = jaxdet.Detector.load("runs/coco/model")           # a directory written by jaxdet.save_model
    out = det.detect(image)                                  # one [H,W,3] uint8 -> dict
    outs = det.detect([img_a, img_b, ...])                   # mixed sizes -> list of dicts, input order

Each image is resized (shorter side min_size, longer at most max_size) and padded into the smallest shape
bucket that holds it (jaxdet.data.transforms); images of one bucket run together in fixed-size batches
(the last batch padded), so the jit-compiled ``detect_batch`` is traced once per bucket: a stream of mixed
sizes compiles at most ``len(buckets)`` times. ``Detector.traces`` counts traces per (batch, H, W).
A bfloat16 model's weights are held in bfloat16 (:func:`jaxdet.models.faster_rcnn.cast_for_inference`).
"""
from __future__ import annotations

from collections import defaultdict
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxdet.data import transforms as T
from jaxdet.models.faster_rcnn import cast_for_inference


class Detector:
    """Wraps a FasterRCNN and its class names for inference.

    Args:
      model: a jaxdet FasterRCNN (switched to eval mode).
      class_names: K names, index = label.
      batch_size: images per compiled call (fixed; the last batch of a bucket is padded).
      min_size, max_size, buckets: preprocessing; default: the model config's (``shape_buckets``).
      score_threshold: drop detections scoring below it in ``detect`` (default: keep all the model returns).
    Raises ValueError for a class-name count that does not match the model, or a bad batch size.
    """

    def __init__(self, model, class_names: Sequence[str], *, batch_size: int = 1, min_size: int | None = None,
                 max_size: int | None = None, buckets: Sequence[tuple[int, int]] | None = None,
                 score_threshold: float = 0.0):
        names = [str(n) for n in class_names]
        if len(names) != model.num_classes:
            raise ValueError(f"{len(names)} class names for a model with num_classes={model.num_classes}")
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        cfg = model.config
        self.model = model
        self.class_names = names
        self.batch_size = int(batch_size)
        self.min_size = int(min_size or cfg.min_size)
        self.max_size = int(max_size or cfg.max_size)
        self.buckets = tuple(tuple(int(v) for v in b) for b in (buckets or cfg.shape_buckets))
        if not self.buckets:
            raise ValueError("at least one shape bucket is needed")
        self.score_threshold = float(score_threshold)
        self.traces: dict[tuple[int, int, int], int] = defaultdict(int)
        model.eval()
        # The compiled call holds its own copy of the parameters with the bfloat16 layers' weights stored in
        # bfloat16: bitwise the same detections in half the weight memory; the caller's model keeps float32.
        self._graphdef = nnx.graphdef(model)
        self._state = cast_for_inference(model)

        def run(state, images, image_hw):
            self.traces[tuple(images.shape[:3])] += 1  # Python side effect: runs once per trace
            return nnx.merge(self._graphdef, state).detect_batch(images, image_hw)

        self._run = jax.jit(run)

    @classmethod
    def load(cls, path, *, config_overrides: dict[str, Any] | None = None, **kwargs) -> "Detector":
        """Detector from a directory written by jaxdet.save_model; kwargs as the constructor."""
        from jaxdet.checkpoint import load_model

        model, meta = load_model(path, **(config_overrides or {}))
        return cls(model, meta["class_names"], **kwargs)

    @property
    def num_compiles(self) -> int:
        return sum(self.traces.values())

    def detect(self, images) -> dict[str, Any] | list[dict[str, Any]]:
        """Detect objects in one uint8 RGB [H,W,3] image (-> dict) or a list of them (-> list of dicts).

        Each dict: boxes float32 [n,4] xyxy in the image's own pixels, scores float32 [n] (descending),
        labels int32 [n] (0..K-1), class_names list[str] [n].
        Raises TypeError (not an array / not uint8) or ValueError (rank, channels, empty, NaN, empty list),
        naming the image index for lists.
        """
        single = isinstance(images, np.ndarray) or (hasattr(images, "__array__") and not isinstance(images, (list, tuple)))
        items = [images] if single else list(images)
        if not items:
            raise ValueError("detect: empty list of images")
        prepared, groups = [], defaultdict(list)
        for i, im in enumerate(items):
            name = "image" if single else f"images[{i}]"
            im = T.check_image(im, name)
            padded, scale, hw = T.resize_to_bucket(im, self.min_size, self.max_size, self.buckets)
            prepared.append((padded, scale, hw, im.shape[:2]))
            groups[padded.shape[:2]].append(i)
        results: list[dict[str, Any] | None] = [None] * len(items)
        bs = self.batch_size
        for (bh, bw), idxs in groups.items():
            for start in range(0, len(idxs), bs):
                chunk = idxs[start:start + bs]
                batch = np.zeros((bs, bh, bw, 3), np.float32)
                hw = np.tile(np.asarray([[bh, bw]], np.float32), (bs, 1))
                for j, i in enumerate(chunk):
                    batch[j] = prepared[i][0]
                    hw[j] = prepared[i][2]
                out = jax.device_get(self._run(self._state, jnp.asarray(batch), jnp.asarray(hw)))
                for j, i in enumerate(chunk):
                    results[i] = self._unpack(out, j, prepared[i][1], prepared[i][3])
        return results[0] if single else results

    def _unpack(self, out, j: int, scale: float, original_hw) -> dict[str, Any]:
        n = int(out["num"][j])
        scores = np.asarray(out["scores"][j, :n], np.float32)
        keep = scores >= self.score_threshold
        boxes = T.unscale_boxes(np.asarray(out["boxes"][j, :n])[keep], scale, original_hw)
        labels = np.asarray(out["labels"][j, :n], np.int32)[keep]
        return {"boxes": boxes, "scores": scores[keep], "labels": labels,
                "class_names": [self.class_names[int(k)] for k in labels]}
