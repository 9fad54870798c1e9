"""Inference front end: uint8 RGB images of any size in, detections in original pixel coordinates out.

    det = jaxdet.Detector.load("runs/coco/model")           # a directory written by jaxdet.save_model
    out = det.detect(image)                                  # one [H,W,3] uint8 -> dict
    outs = det.detect([img_a, img_b, ...])                   # mixed sizes -> list of dicts, input order
    for out in det.detect_stream(paths_or_images):           # many images: file paths or arrays, in order
        ...

Each image is resized (shorter side min_size, longer at most max_size) and padded into the smallest shape
bucket that holds it (jaxdet.data.transforms); images of one bucket run together in fixed-size batches
(the last batch padded), so the jit-compiled ``detect_batch`` is traced once per bucket: a stream of mixed
sizes compiles at most ``len(buckets)`` times. ``Detector.traces`` counts traces per (batch, H, W).
A bfloat16 model's weights are held in bfloat16 (:func:`jaxdet.models.faster_rcnn.cast_for_inference`).

The host does only what must happen there, and overlaps it with the device, as training's input pipeline
does (``jaxdet.data.loader``):
- decoding (for paths) and the OpenCV resize run on uint8 in a pool of threads (OpenCV releases the GIL),
  ahead of the batch that needs them;
- the images travel as uint8 (a quarter of float32's bytes) and are normalized on the device
  (:func:`jaxdet.data.loader.normalize_on_device`, equal to the host's ``transforms.normalize``);
- with ``upload="per_image"`` (the default) each padded image is copied to the device by the thread that
  prepared it and the batch is stacked there, so neither the batch's host copy nor its host-to-device copy
  runs on the thread that dispatches; ``upload="batch"`` assembles the uint8 batch on the host and copies it
  once (the same detections: the device sees the same bytes);
- a batch is dispatched before the previous one's results are fetched (JAX dispatch is asynchronous), so the
  device computes batch k while the host unpacks batch k - 1 and assembles batch k + 1.
"""
from __future__ import annotations

import concurrent.futures
import itertools
import os
from collections import defaultdict, deque
from typing import Any, Iterable, Iterator, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxdet.data import transforms as T
from jaxdet.data.loader import load_image, normalize_on_device, resize_pad_uint8
from jaxdet.models.faster_rcnn import cast_for_inference


def _ordered_ahead(pool, fn, items: Iterable, depth: int) -> Iterator:
    """``map(fn, items)`` on ``pool`` with up to ``depth`` calls in flight, results in input order; an
    exception of ``fn`` re-raises here, at its item."""
    pending: deque = deque()
    for x in items:
        pending.append(pool.submit(fn, x))
        if len(pending) >= depth:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()


class Detector:
    """Wraps a FasterRCNN and its class names for inference.

    Args:
      model: a jaxdet FasterRCNN (switched to eval mode).
      class_names: K names, index = label.
      batch_size: images per compiled call (fixed; the last batch of a bucket is padded).
      min_size, max_size, buckets: preprocessing; default: the model config's (``shape_buckets``).
      score_threshold: drop detections scoring below it in ``detect`` (default: keep all the model returns).
      threads: host threads that decode and resize images.
      prefetch: batches prepared ahead of the one on the device.
      upload: "per_image" (each prepared image copied to the device from its host thread, the batch stacked
        on the device) or "batch" (the batch assembled on the host, one copy).
    Raises ValueError for a class-name count that does not match the model, a bad batch size, thread or
    prefetch count, or an unknown upload.
    """

    def __init__(self, model, class_names: Sequence[str], *, batch_size: int = 1, min_size: int | None = None,
                 max_size: int | None = None, buckets: Sequence[tuple[int, int]] | None = None,
                 score_threshold: float = 0.0, threads: int = 4, prefetch: int = 2, upload: str = "per_image"):
        names = [str(n) for n in class_names]
        if len(names) != model.num_classes:
            raise ValueError(f"{len(names)} class names for a model with num_classes={model.num_classes}")
        for key, v in (("batch_size", batch_size), ("threads", threads), ("prefetch", prefetch)):
            if int(v) < 1:
                raise ValueError(f"{key} must be >= 1, got {v}")
        if upload not in ("per_image", "batch"):
            raise ValueError(f"upload must be 'per_image' or 'batch', got {upload!r}")
        self.upload = upload
        self._blanks: dict[tuple, jax.Array] = {}
        cfg = model.config
        self.model = model
        self.class_names = names
        self.batch_size = int(batch_size)
        self.threads, self.prefetch = int(threads), int(prefetch)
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

        def run(state, images_u8, image_hw):
            if isinstance(images_u8, (tuple, list)):  # upload="per_image": B device images [Hb, Wb, 3]
                images_u8 = jnp.stack(images_u8)
            self.traces[tuple(images_u8.shape[:3])] += 1  # Python side effect: runs once per trace
            images = normalize_on_device(images_u8, image_hw)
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
        labels int32 [n] (0..K-1), class_names list[str] [n]. The images of a list are grouped by bucket
        (fewest padded batches) and returned in input order.
        Raises TypeError (not an array / not uint8) or ValueError (rank, channels, empty, NaN, empty list),
        naming the image index for lists.
        """
        single = isinstance(images, np.ndarray) or (hasattr(images, "__array__") and not isinstance(images, (list, tuple)))
        items = [images] if single else list(images)
        if not items:
            raise ValueError("detect: empty list of images")
        checked = [T.check_image(im, "image" if single else f"images[{i}]") for i, im in enumerate(items)]
        bucket = [self._bucket_of(im.shape[:2]) for im in checked]
        order = sorted(range(len(checked)), key=lambda i: (bucket[i], i))
        results: list[dict[str, Any] | None] = [None] * len(checked)
        for i, out in zip(order, self.detect_stream(checked[i] for i in order)):
            results[i] = out
        return results[0] if single else results

    def detect_stream(self, images: Iterable, *, progress: bool = False,
                      total: int | None = None) -> Iterator[dict[str, Any]]:
        """Detections of a stream of images, one dict (as :meth:`detect`) per image, in input order.

        ``images``: uint8 RGB [H,W,3] arrays or image file paths (decoded with OpenCV on the host threads),
        any iterable, consumed lazily. Images of one bucket share a batch, gathered within a window of
        ``batch_size * len(buckets)`` images (see :meth:`_bucket_batches`), so an interleaved stream of
        sizes still runs in full batches; results come back in input order. ``progress``: a tqdm bar
        (``total`` images, when known).
        Raises as :meth:`detect` (naming ``images[i]``); for a path, FileNotFoundError (missing) or ValueError
        (undecodable or truncated), naming the file (:func:`jaxdet.data.loader.load_image`)."""
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=total, desc="detect", unit="img")
        with concurrent.futures.ThreadPoolExecutor(self.threads) as pool:
            prepared = _ordered_ahead(pool, self._prepare_one, enumerate(images), self.batch_size * self.prefetch)
            inflight: deque = deque()
            done: dict[int, dict[str, Any]] = {}
            nxt = 0
            for batch in itertools.chain(self._bucket_batches(prepared), [None]):  # None: the end, drain the rest
                if batch is not None:
                    inflight.append(self._dispatch(batch))
                while len(inflight) > (1 if batch is not None else 0):
                    done.update(self._finish(inflight.popleft(), bar))
                while nxt in done:
                    yield done.pop(nxt)
                    nxt += 1
        if bar is not None:
            bar.close()

    # ------------------------------------------------------------------------------------------------
    # The stream's stages

    def _bucket_of(self, hw) -> tuple[int, int]:
        s = T.resize_scale(hw[0], hw[1], self.min_size, self.max_size)
        return T.choose_bucket(T.resized_hw(hw[0], hw[1], s), self.buckets)

    def _prepare_one(self, item) -> tuple:
        """(index, image or path) -> (uint8 [Hb, Wb, 3] padded, scale, valid (h, w), original (H, W), index);
        runs on a host thread. With ``upload="per_image"`` the padded image is already a device array."""
        i, im = item
        if isinstance(im, (str, os.PathLike)):
            im = load_image(os.fspath(im))
        im = T.check_image(im, f"images[{i}]")
        padded, scale, hw = resize_pad_uint8(im, self.min_size, self.max_size, self.buckets)
        if self.upload == "per_image":
            padded = jax.device_put(padded)
        return padded, scale, hw, im.shape[:2], i

    def _bucket_batches(self, prepared: Iterator[tuple]) -> Iterator[list[tuple]]:
        """Groups prepared images by bucket into lists of at most ``batch_size``, within a window of
        ``batch_size * len(buckets)`` images: a full bucket goes at once; when the window is full, the bucket
        of its oldest image goes, partly filled, so that no image waits for more than a window of others."""
        pending: dict[tuple, list[tuple]] = {}
        window = self.batch_size * len(self.buckets)
        waiting = 0
        for p in prepared:
            group = pending.setdefault(p[0].shape, [])
            group.append(p)
            waiting += 1
            if len(group) == self.batch_size:
                waiting -= len(group)
                yield pending.pop(p[0].shape)
            elif waiting >= window:
                oldest = min(pending, key=lambda k: pending[k][0][4])
                waiting -= len(pending[oldest])
                yield pending.pop(oldest)
        for key in sorted(pending, key=lambda k: pending[k][0][4]):
            yield pending[key]

    def _dispatch(self, batch: list[tuple]) -> tuple:
        """Sends one padded uint8 batch to the device and starts the call; returns without waiting. A partial
        batch is filled with zero images (their detections are dropped by ``_finish``)."""
        bh, bw = batch[0][0].shape[:2]
        hw = np.tile(np.asarray([[bh, bw]], np.float32), (self.batch_size, 1))
        for j, p in enumerate(batch):
            hw[j] = p[2]
        if self.upload == "per_image":
            key = (bh, bw)
            if key not in self._blanks:
                self._blanks[key] = jax.device_put(np.zeros((bh, bw, 3), np.uint8))
            images = tuple(p[0] for p in batch) + (self._blanks[key],) * (self.batch_size - len(batch))
        else:
            images = np.zeros((self.batch_size, bh, bw, 3), np.uint8)
            for j, p in enumerate(batch):
                images[j] = p[0]
            images = jnp.asarray(images)
        out = self._run(self._state, images, jnp.asarray(hw))
        for leaf in jax.tree.leaves(out):
            leaf.copy_to_host_async()
        return out, batch

    def _finish(self, dispatched: tuple, bar) -> dict[int, dict[str, Any]]:
        """Waits for a dispatched batch; {stream index: detections} of its images."""
        out, batch = dispatched
        out = jax.device_get(out)
        if bar is not None:
            bar.update(len(batch))
        return {p[4]: self._unpack(out, j, p[1], p[3]) for j, p in enumerate(batch)}

    def _unpack(self, out, j: int, scale: float, original_hw) -> dict[str, Any]:
        n = int(out["num"][j])
        scores = np.asarray(out["scores"][j, :n], np.float32)
        keep = scores >= self.score_threshold
        boxes = T.unscale_boxes(np.asarray(out["boxes"][j, :n])[keep], scale, original_hw)
        labels = np.asarray(out["labels"][j, :n], np.int32)[keep]
        return {"boxes": boxes, "scores": scores[keep], "labels": labels,
                "class_names": [self.class_names[int(k)] for k in labels]}
