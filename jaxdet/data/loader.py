"""Training input pipeline: OpenCV decode, resize into padded shape buckets, flips, padded ground truth.

Order and augmentation are a pure function of ``(seed, epoch)``, so a run resumed at global step ``s``
sees exactly the batches an uninterrupted run would (``iterate(start_step=s)``).

Batching by bucket: every image's bucket follows from its annotated size (the same rule as
:func:`jaxdet.data.transforms.resize_to_bucket`), so images are grouped per bucket and every batch has one
static shape (one compile per bucket). Per epoch: permute the images, split each bucket's list into batches
(a bucket's last, incomplete batch is filled with that bucket's first images of the epoch, so every image
is seen at least once per epoch and the epoch length is constant), shuffle the batch order.

Images leave the host as uint8 (resized and padded exactly as ``resize_to_bucket``) and are normalized on the
accelerator (:func:`normalize_on_device`): a quarter of the bytes and no float work on the host.

Several processes (``jax.distributed``): the plan above is global (every process computes the same one from
``(seed, epoch)``) and process ``p`` of ``P`` decodes only rows ``[p * B / P, (p + 1) * B / P)`` of each global
batch of ``B`` images, the rows its devices hold in the train step's batch-sharded mesh.

Decoding runs on a pool of threads (OpenCV releases the GIL) feeding a bounded queue from a background
thread; :attr:`TrainLoader.wait_seconds` accumulates the time the consumer waited, for the train loop's
"input pipeline share" of step time.
"""
from __future__ import annotations

import concurrent.futures
import queue
import threading
import warnings
from collections.abc import Iterator

import cv2
import numpy as np

from jaxdet.data import transforms
from jaxdet.data.coco import DetectionDataset, ImageRecord

__all__ = ["TrainLoader", "load_image", "prepare_example", "resize_pad_uint8", "normalize_on_device"]


def _jpeg_complete(b: bytes) -> bool:
    """Whether a JPEG stream reaches its end-of-image marker (bytes after it, e.g. an appended video, are
    allowed). Segments are skipped by their length (an EXIF thumbnail's own markers stay inside its APP1),
    entropy-coded data up to the next marker that is neither a stuffed ``FF00`` nor a restart marker."""
    i, n = 2, len(b)
    while i + 1 < n:
        if b[i] != 0xFF:  # stray bytes between segments: libjpeg skips them, so do we
            i = b.find(b"\xff", i)
            if i < 0:
                return False
            continue
        m = b[i + 1]
        if m == 0xD9:
            return True
        if m == 0xFF or m == 0x01 or 0xD0 <= m <= 0xD7:  # fill byte, TEM, RSTn: no length field
            i += 1 if m == 0xFF else 2
            continue
        if i + 4 > n:
            return False
        i += 2 + int.from_bytes(b[i + 2:i + 4], "big")
        if m == 0xDA:  # start of scan: the entropy-coded data runs to the next real marker
            while True:
                j = b.find(b"\xff", i)
                if j < 0 or j + 1 >= n:
                    return False
                if b[j + 1] == 0x00 or 0xD0 <= b[j + 1] <= 0xD7:
                    i = j + 2
                    continue
                i = j
                break
    return False


def _png_complete(b: bytes) -> bool:
    """Whether a PNG stream's chunks run whole up to its IEND chunk."""
    i, n = 8, len(b)
    while i + 8 <= n:
        length, kind = int.from_bytes(b[i:i + 4], "big"), b[i + 4:i + 8]
        i += 12 + length
        if kind == b"IEND":
            return i <= n
    return False


def load_image(path: str) -> np.ndarray:
    """Read an image file as uint8 RGB [H, W, 3].

    Raises FileNotFoundError if the file is missing, ValueError naming the file if OpenCV cannot decode it or
    if a JPEG or PNG is cut short (OpenCV would decode the part that is there and fill the rest with grey,
    warning on stderr only): an image that is not all there is an error, not a half-grey input.
    """
    try:
        with open(path, "rb") as f:
            data = f.read()
    except FileNotFoundError:
        raise FileNotFoundError(f"cannot read image {path}: no such file") from None
    except OSError as e:
        raise ValueError(f"cannot read image {path}: {e}") from None
    if (data[:2] == b"\xff\xd8" and not _jpeg_complete(data)) or \
            (data[:8] == b"\x89PNG\r\n\x1a\n" and not _png_complete(data)):
        raise ValueError(f"image {path} is truncated: its data ends before the end-of-image marker "
                         f"({len(data)} bytes); re-copy or re-encode it")
    im = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if im is None:
        raise ValueError(f"cannot read image {path}: not an image OpenCV can decode ({len(data)} bytes)")
    return cv2.cvtColor(im, cv2.COLOR_BGR2RGB)


def resize_pad_uint8(image: np.ndarray, min_size: int, max_size: int, buckets) -> tuple[np.ndarray, float, tuple[int, int]]:
    """:func:`jaxdet.data.transforms.resize_to_bucket` without the normalization: the same scale, OpenCV
    resize and bucket, padded with zeros, still uint8. ``normalize_on_device`` of the result equals
    ``resize_to_bucket``'s output (normalizing on the accelerator moves 4x fewer bytes and frees the host).

    Returns (uint8 [Hb, Wb, 3], scale, (h, w) valid size).
    """
    image = transforms.check_image(image)
    h, w = image.shape[:2]
    scale = transforms.resize_scale(h, w, min_size, max_size)
    nh, nw = transforms.resized_hw(h, w, scale)
    bh, bw = transforms.choose_bucket((nh, nw), buckets)
    resized = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR) if (nh, nw) != (h, w) else image
    out = np.zeros((bh, bw, 3), np.uint8)
    out[:nh, :nw] = resized
    return out, scale, (nh, nw)


def normalize_on_device(images, image_hw):
    """uint8 [B, Hb, Wb, 3] padded images -> float32 normalized as :func:`jaxdet.data.transforms.normalize`,
    with the padding (outside each ``image_hw`` [B, 2]) set to 0 as ``resize_to_bucket`` pads. Jit-able."""
    import jax.numpy as jnp

    x = images.astype(jnp.float32) * jnp.float32(1 / 255)
    x = (x - jnp.asarray(transforms.IMAGENET_MEAN)) / jnp.asarray(transforms.IMAGENET_STD)
    hw = jnp.asarray(image_hw, jnp.float32)
    ys = jnp.arange(images.shape[1], dtype=jnp.float32)[None, :, None]
    xs = jnp.arange(images.shape[2], dtype=jnp.float32)[None, None, :]
    inside = (ys < hw[:, 0, None, None]) & (xs < hw[:, 1, None, None])
    return jnp.where(inside[..., None], x, 0.0)


def prepare_example(rec: ImageRecord, image: np.ndarray, flip: bool, *, min_size: int, max_size: int,
                    buckets, max_gt: int) -> dict:
    """One training example: resized + padded uint8 image and padded ground truth.

    Args:
      rec: its record (boxes in original pixels). image: uint8 RGB [H, W, 3] as decoded.
      flip: mirror left-right.
      min_size, max_size, buckets: resize rule and padded shapes (jaxdet.data.transforms).
      max_gt: ground-truth slots; extra boxes are dropped (counted in ``dropped``).

    Returns:
      dict image uint8 [Hb, Wb, 3] (normalize with :func:`normalize_on_device`), image_hw float32 [2],
      gt_boxes float32 [max_gt, 4] (resized pixels), gt_labels int32 [max_gt], gt_mask bool [max_gt],
      dropped int.
    """
    h, w = image.shape[:2]
    boxes = np.asarray(rec.boxes, np.float32).reshape(-1, 4)
    if (h, w) != (rec.height, rec.width):
        # The file disagrees with its annotation (e.g. EXIF rotation): boxes follow the annotated size.
        boxes = boxes * np.array([w / rec.width, h / rec.height] * 2, np.float32)
    if flip:
        image = transforms.hflip_image(image)
        boxes = transforms.hflip_boxes(boxes, w)
    padded, scale, (nh, nw) = resize_pad_uint8(image, min_size, max_size, buckets)
    boxes = transforms.scale_boxes(boxes, scale)
    n = min(len(boxes), max_gt)
    gb = np.zeros((max_gt, 4), np.float32)
    gl = np.zeros((max_gt,), np.int32)
    gm = np.zeros((max_gt,), bool)
    gb[:n] = boxes[:n]
    gl[:n] = np.asarray(rec.labels, np.int32)[:n]
    gm[:n] = True
    return {"image": padded, "image_hw": np.array([nh, nw], np.float32), "gt_boxes": gb, "gt_labels": gl,
            "gt_mask": gm, "dropped": len(boxes) - n}


class TrainLoader:
    """Deterministic, resumable, background-threaded batches of a :class:`DetectionDataset`.

    Args:
      ds: the dataset (must hold at least one image).
      batch_size: images per batch.
      min_size, max_size, buckets: resize rule and padded (H, W) buckets.
      max_gt: ground-truth slots per image.
      flip: random horizontal flips with probability 1/2.
      seed: order and flips.
      threads: decoding threads; prefetch: batches queued ahead.
      process_index, process_count: this process's share of every batch (multi-process training): rows
        ``[process_index * b, (process_index + 1) * b)`` with ``b = batch_size // process_count``.

    Batches are dicts of NumPy arrays with a leading batch axis: ``images`` uint8 [B, Hb, Wb, 3] (padded with
    0; :func:`normalize_on_device` inside the train step),
    ``image_hw`` float32 [B, 2], ``gt_boxes`` float32 [B, G, 4], ``gt_labels`` int32 [B, G], ``gt_mask``
    bool [B, G], ``indices`` int64 [B] (record indices), ``flips`` bool [B], ``step`` int. With ``process_count > 1``
    the leading axis is this process's ``batch_size // process_count`` rows; ``batch_size`` and
    ``steps_per_epoch`` stay global.

    Raises:
      ValueError: empty dataset, an image no bucket holds, a batch size not divisible by ``process_count``, or
        ``process_index`` outside ``[0, process_count)``.
    """

    def __init__(self, ds: DetectionDataset, *, batch_size: int, min_size: int, max_size: int, buckets,
                 max_gt: int = 100, flip: bool = True, seed: int = 0, threads: int = 4, prefetch: int = 4,
                 process_index: int = 0, process_count: int = 1):
        if len(ds.records) == 0:
            raise ValueError("the training set has no images")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if process_count < 1 or not 0 <= process_index < process_count:
            raise ValueError(f"need 0 <= process_index < process_count, got {process_index}, {process_count}")
        if batch_size % process_count:
            raise ValueError(f"batch_size={batch_size} is not a multiple of the {process_count} processes")
        self.ds = ds
        self.batch_size = int(batch_size)
        self.min_size, self.max_size = int(min_size), int(max_size)
        self.buckets = tuple(tuple(int(v) for v in b) for b in buckets)
        self.max_gt = int(max_gt)
        self.flip = bool(flip)
        self.seed = int(seed)
        self.threads = max(1, int(threads))
        self.prefetch = max(1, int(prefetch))
        self.process_index, self.process_count = int(process_index), int(process_count)
        per = self.batch_size // self.process_count
        self._rows = slice(self.process_index * per, (self.process_index + 1) * per)
        self.wait_seconds = 0.0
        self._warned_drop = False
        self.bucket_of = []
        for r in ds.records:
            s = transforms.resize_scale(r.height, r.width, self.min_size, self.max_size)
            self.bucket_of.append(transforms.choose_bucket(transforms.resized_hw(r.height, r.width, s), self.buckets))
        self._groups = {}
        for i, b in enumerate(self.bucket_of):
            self._groups.setdefault(b, []).append(i)
        self.steps_per_epoch = sum(-(-len(v) // self.batch_size) for v in self._groups.values())

    def epoch_plan(self, epoch: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """The epoch's global batches as (record indices [B], flips [B]); a pure function of (seed, epoch),
        the same in every process."""
        rng = np.random.default_rng([self.seed, int(epoch)])
        perm = rng.permutation(len(self.ds.records))
        flips = (rng.random(len(self.ds.records)) < 0.5) & self.flip
        batches = []
        for b in sorted(self._groups):
            members = set(self._groups[b])
            order = [int(i) for i in perm if int(i) in members]
            for s in range(0, len(order), self.batch_size):
                chunk = order[s:s + self.batch_size]
                chunk += [order[j % len(order)] for j in range(self.batch_size - len(chunk))]
                batches.append(np.asarray(chunk, np.int64))
        order_b = rng.permutation(len(batches))
        return [(batches[j], flips[batches[j]]) for j in order_b]

    def _make_batch(self, pool, idx, flips, step):
        idx, flips = idx[self._rows], flips[self._rows]     # this process's rows of the global batch
        futs = [pool.submit(self._example, int(i), bool(f)) for i, f in zip(idx, flips)]
        ex = [f.result() for f in futs]
        dropped = sum(e["dropped"] for e in ex)
        if dropped and not self._warned_drop:
            self._warned_drop = True
            warnings.warn(f"more than max_gt={self.max_gt} boxes in an image: {dropped} boxes dropped in step "
                          f"{step} (raise max_gt); further drops are not reported", stacklevel=2)
        return {
            "images": np.stack([e["image"] for e in ex]),
            "image_hw": np.stack([e["image_hw"] for e in ex]),
            "gt_boxes": np.stack([e["gt_boxes"] for e in ex]),
            "gt_labels": np.stack([e["gt_labels"] for e in ex]),
            "gt_mask": np.stack([e["gt_mask"] for e in ex]),
            "indices": np.asarray(idx, np.int64), "flips": np.asarray(flips, bool), "step": int(step),
        }

    def _example(self, i, flip):
        rec = self.ds.records[i]
        return prepare_example(rec, load_image(rec.path), flip, min_size=self.min_size, max_size=self.max_size,
                               buckets=self.buckets, max_gt=self.max_gt)

    def batch_at(self, step: int) -> dict:
        """The batch of global step ``step``, synchronously (what :meth:`iterate` yields there)."""
        epoch, j = divmod(int(step), self.steps_per_epoch)
        idx, flips = self.epoch_plan(epoch)[j]
        with concurrent.futures.ThreadPoolExecutor(self.threads) as pool:
            return self._make_batch(pool, idx, flips, step)

    def iterate(self, start_step: int = 0, num_steps: int | None = None) -> Iterator[dict]:
        """Batches for global steps ``start_step, start_step + 1, ...`` (``num_steps`` of them, or forever),
        prepared on background threads. Errors in the workers re-raise here. Close the generator (or let it
        finish) to stop the threads."""
        q: queue.Queue = queue.Queue(maxsize=self.prefetch)
        stop = threading.Event()
        end = None if num_steps is None else int(start_step) + int(num_steps)

        def producer():
            try:
                with concurrent.futures.ThreadPoolExecutor(self.threads) as pool:
                    step = int(start_step)
                    epoch, j = divmod(step, self.steps_per_epoch)
                    while not stop.is_set() and (end is None or step < end):
                        plan = self.epoch_plan(epoch)
                        while j < len(plan) and not stop.is_set() and (end is None or step < end):
                            idx, flips = plan[j]
                            item = self._make_batch(pool, idx, flips, step)
                            while not stop.is_set():
                                try:
                                    q.put(item, timeout=0.1)
                                    break
                                except queue.Full:
                                    continue
                            j += 1
                            step += 1
                        epoch, j = epoch + 1, 0
                q.put(None)
            except BaseException as e:  # handed to the consumer
                q.put(e)

        t = threading.Thread(target=producer, name="jaxdet-loader", daemon=True)
        t.start()
        import time

        try:
            while True:
                t0 = time.perf_counter()
                item = q.get()
                self.wait_seconds += time.perf_counter() - t0
                if item is None:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()
            while t.is_alive():
                try:
                    q.get_nowait()
                except queue.Empty:
                    pass
                t.join(timeout=0.05)
