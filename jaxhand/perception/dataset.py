"""Synthetic detection dataset: rendered tabletop scenes with COCO annotations, depth and camera parameters.

Layout under the output directory ``DIR``::

    images/000123.png        RGB uint8 (H x W)
    depth/000123.png         uint16 z-depth in millimetres, 0 = no reading   (depth_format "png16", default)
    depth/000123.npy         float32 z-depth in metres, 0 = no reading      (depth_format "npy")
    camera/000123.json       intrinsics, T_world_cam (OpenCV axes), table height, the objects' ground truth
                             (and ``distractors``, when the scene has any)
    annotations/train.json   COCO detection files; ``file_name`` is relative to DIR/images
    annotations/val.json
    annotations/test.json
    meta.json                the config used and counts

Every frame passes through the sensor model ``DatasetConfig.sensor`` (:mod:`jaxhand.world.sensor`; seeded by
``frame_seed(seed, i)``) before it is written: the images and depth are what that sensor reports, the boxes and
masks the rendered truth (registered to the depth); each camera file and meta.json name the sensor.

Boxes are the visible projection of each object (segmentation render, geoms -> object, confined to the
projection of the object's own geometry so that stray labels of an OpenGL implementation cannot stretch a
box: :func:`confine_to_projection`), xyxy turned into COCO ``[x, y, w, h]`` pixels; ``area`` is the visible pixel count and ``segmentation`` its RLE; ``iscrowd``
is 0; categories are :data:`jaxhand.world.objects.CLASSES` with ids 1..K. Objects with fewer than ``min_area``
visible pixels get no annotation (they stay in the camera JSON with ``annotated: false``). Distractors
(:mod:`jaxhand.world.distractors`, ``SceneConfig.randomization.num_distractors``) are background: no annotation,
no object label, and the object pixels they hide are not the object's.

What the scenes vary is ``DatasetConfig.scene`` (:mod:`jaxhand.world.scene`'s ``WORLDS``: ``default``, the world of
``tabletop-v1``, or ``randomized``, for training a detector on what it must not rely on); meta.json records it whole.

Determinism: scene ``i`` is drawn from ``numpy.random.default_rng([seed, i])``, and the split of the
indices from ``default_rng([seed, 2**32 - 1])``; the files do not depend on the number of workers.
Read a split with ``jaxdet.data.coco.load_coco(DIR/annotations/train.json, DIR/images)`` or pycocotools.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np

from jaxhand.world import scene as S
from jaxhand.world import sensor as sensor_model
from jaxhand.world.objects import CLASSES

SPLITS = ("train", "val", "test")
DEPTH_FORMATS = ("png16", "npy")


@dataclasses.dataclass
class DatasetConfig:
    """What to render.

    Attributes:
      n: number of images. seed: base seed.
      height, width: image size (pixels; the camera keeps its field of view).
      split_fractions: (train, val, test) fractions, summing to 1.
      min_area: fewest visible pixels for an object to be annotated.
      depth_format: "png16" (uint16 millimetres) or "npy" (float32 metres).
      scene: SceneConfig the scenes are drawn from (its camera size is replaced by height / width); e.g.
        ``jaxhand.world.scene.world_config("randomized")``.
      sensor: name of the sensor preset (:data:`jaxhand.world.sensor.PRESETS`); "ideal" (the library's
        default, today's frames bit for bit) or "kinect_v2" (``render-dataset``'s default).
    """

    n: int = 100
    seed: int = 0
    height: int = 424
    width: int = 512
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
    min_area: int = 30
    depth_format: str = "png16"
    scene: S.SceneConfig = dataclasses.field(default_factory=S.default_config)
    sensor: str = "ideal"

    def validate(self) -> None:
        """Raises ValueError on bad settings."""
        if int(self.n) != self.n or self.n < 1:
            raise ValueError(f"n must be a positive integer, got {self.n}")
        if self.height < 16 or self.width < 16:
            raise ValueError(f"image size must be at least 16 x 16, got {self.height} x {self.width}")
        f = self.split_fractions
        if len(f) != 3 or any(x < 0 for x in f) or not math.isclose(sum(f), 1.0, abs_tol=1e-6):
            raise ValueError(f"split_fractions must be 3 non-negative numbers summing to 1, got {f}")
        if self.depth_format not in DEPTH_FORMATS:
            raise ValueError(f"depth_format must be one of {DEPTH_FORMATS}, got {self.depth_format!r}")
        if self.min_area < 1:
            raise ValueError(f"min_area must be >= 1, got {self.min_area}")
        sensor_model.preset(self.sensor)
        self.scene_config().validate()

    def scene_config(self) -> S.SceneConfig:
        cam = dataclasses.replace(self.scene.camera, height=int(self.height), width=int(self.width))
        return dataclasses.replace(self.scene, camera=cam)


def default_config() -> DatasetConfig:
    """100 Kinect-resolution (424 x 512) images, seed 0, 80/10/10 splits."""
    return DatasetConfig()


def split_assignment(n: int, seed: int, fractions=(0.8, 0.1, 0.1)) -> list[str]:
    """Split name of each image index (deterministic in (n, seed)): a seeded permutation cut into
    ``round(fraction * n)``-sized parts (every split with a positive fraction gets at least one image)."""
    perm = np.random.default_rng([seed, 2**32 - 1]).permutation(n)
    f = np.asarray(fractions, dtype=np.float64)
    counts = np.floor(f * n).astype(int)
    # Remainder to the largest fractional parts; then every split with a positive fraction gets at least
    # one image when there are enough (taken from the largest split).
    for k in np.argsort(-(f * n - counts), kind="stable")[: n - counts.sum()]:
        counts[k] += 1
    for k in range(3):
        if f[k] > 0 and counts[k] == 0 and n >= int((f > 0).sum()):
            counts[int(np.argmax(counts))] -= 1
            counts[k] += 1
    out = [""] * n
    start = 0
    for name, c in zip(SPLITS, counts):
        for i in perm[start:start + c]:
            out[int(i)] = name
        start += c
    return out


def _rle(mask: np.ndarray) -> dict:
    from pycocotools import mask as mask_utils

    r = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(v) for v in r["size"]], "counts": r["counts"].decode("ascii")}


def confine_to_projection(segmentation: np.ndarray, projected: np.ndarray, margin: float = 1.0) -> np.ndarray:
    """The segmentation with every object label outside that object's projected-geometry box set to
    background.

    An object's pixels cannot lie outside the projection of its own geometry (:func:`jaxhand.scene.
    projected_boxes`), so a label there is an artefact of the renderer, not of the scene. Confining the
    labels makes the annotations a function of the scene alone, whichever OpenGL implementation renders it.

    Args:
      segmentation: [H, W] int labels (object index >= 0, negatives kept as they are).
      projected: [N, 4] xyxy pixels (NaN rows leave that object's labels alone).
      margin: pixels of slack around each box (a pixel is kept if any part of it is within the box).

    Returns: [H, W] int32, a new array.
    """
    seg = np.array(segmentation, dtype=np.int32, copy=True)
    h, w = seg.shape
    cols, rows = np.arange(w) + 0.5, np.arange(h) + 0.5
    for i, b in enumerate(np.asarray(projected, dtype=np.float64)):
        if not np.all(np.isfinite(b)):
            continue
        inside = ((rows[:, None] >= b[1] - margin) & (rows[:, None] <= b[3] + margin)
                  & (cols[None, :] >= b[0] - margin) & (cols[None, :] <= b[2] + margin))
        seg[(seg == i) & ~inside] = S.SEG_BACKGROUND
    return seg


def render_item(index: int, cfg: DatasetConfig, out_dir: str) -> dict:
    """Renders scene ``index`` and writes its image, depth and camera files.

    Returns a record: ``file_name``, ``width``, ``height``, ``annotations`` (COCO fields except ids) and
    ``camera`` (what camera/{index}.json holds)."""
    import cv2

    sc = S.sample_scene(np.random.default_rng([cfg.seed, index]), cfg.scene_config())
    with S.SceneRenderer(sc) as r:
        out = r.render()
        projected = S.projected_boxes(r.model, r.data, sc, out.intrinsics, out.T_world_cam)
    out = sensor_model.apply(out, cfg.sensor, sensor_model.frame_seed(cfg.seed, index))
    segmentation = confine_to_projection(out.segmentation, projected)
    stem = f"{index:06d}"
    ok = cv2.imwrite(os.path.join(out_dir, "images", stem + ".png"), out.rgb[:, :, ::-1])
    if cfg.depth_format == "png16":
        depth_file = f"depth/{stem}.png"
        mm = np.clip(np.round(out.depth * 1000.0), 0, 65535).astype(np.uint16)
        ok &= cv2.imwrite(os.path.join(out_dir, depth_file), mm)
    else:
        depth_file = f"depth/{stem}.npy"
        np.save(os.path.join(out_dir, depth_file), out.depth.astype(np.float32))
    if not ok:
        raise OSError(f"could not write image files for index {index} under {out_dir}")
    boxes, areas = S.visible_boxes(segmentation, len(sc.objects), cfg.min_area)
    anns, objects = [], []
    for i, o in enumerate(sc.objects):
        annotated = bool(areas[i] > 0)
        x0, y0, x1, y1 = (float(v) for v in boxes[i])
        objects.append({"name": o.name, "kind": o.spec.kind, "category_id": o.category + 1,
                        "position": list(o.pos), "yaw": o.yaw, "size": list(o.spec.size),
                        "mass": o.spec.mass, "visible_area": int((segmentation == i).sum()),
                        "annotated": annotated, "bbox_xyxy": [x0, y0, x1, y1] if annotated else None,
                        "projected_bbox_xyxy": [float(v) for v in projected[i]],
                        "stray_pixels": int((out.segmentation == i).sum() - (segmentation == i).sum())})
        if annotated:
            anns.append({"category_id": o.category + 1, "bbox": [x0, y0, x1 - x0, y1 - y0],
                         "area": float(areas[i]), "iscrowd": 0, "segmentation": _rle(segmentation == i),
                         "object_index": i})
    camera = {"image": f"images/{stem}.png", "depth": depth_file,
              "depth_unit": "mm" if cfg.depth_format == "png16" else "m",
              "depth_kind": "z-depth along the optical axis; 0 = no reading",
              "intrinsics": out.intrinsics.to_dict(), "T_world_cam": out.T_world_cam.tolist(),
              "camera_convention": "opencv (x right, y down, z forward); T_world_cam maps camera to world",
              "table_z": sc.table_z, "seed": [int(cfg.seed), int(index)], "sensor": out.sensor,
              "registration_px": list(out.registration_px), "objects": objects}
    if sc.distractors:
        camera["distractors"] = [d.to_dict() for d in sc.distractors]
    with open(os.path.join(out_dir, "camera", stem + ".json"), "w") as f:
        json.dump(camera, f, indent=1)
    return {"index": index, "file_name": stem + ".png", "width": int(cfg.width), "height": int(cfg.height),
            "annotations": anns, "camera": camera}


def _worker(args):
    index, cfg, out_dir = args
    return render_item(index, cfg, out_dir)


def coco_categories() -> list[dict]:
    """COCO categories of :data:`CLASSES` (ids 1..K)."""
    return [{"id": i + 1, "name": n, "supercategory": "tabletop"} for i, n in enumerate(CLASSES)]


def render_dataset(out_dir: str, cfg: DatasetConfig | None = None, *, workers: int = 1,
                   progress: bool = True) -> dict:
    """Renders ``cfg.n`` scenes into ``out_dir`` (layout in the module docstring).

    Args:
      out_dir: output directory (created; existing files of the same names are overwritten).
      cfg: DatasetConfig (``default_config()`` if None).
      workers: processes rendering in parallel (each with its own OpenGL context); 1 renders in-process.
      progress: show a tqdm progress bar.

    Returns:
      summary dict: counts of images and annotations per split, paths of the annotation files.

    Raises:
      ValueError: bad config or workers < 1.
    """
    cfg = default_config() if cfg is None else cfg
    cfg.validate()
    if int(workers) != workers or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers}")
    for sub in ("images", "depth", "camera", "annotations"):
        os.makedirs(os.path.join(out_dir, sub), exist_ok=True)
    from tqdm import tqdm

    jobs = [(i, cfg, out_dir) for i in range(cfg.n)]
    bar = tqdm(total=cfg.n, desc="render-dataset", unit="img", disable=not progress)
    records = []
    if workers == 1:
        for job in jobs:
            records.append(_worker(job))
            bar.update()
    else:
        import multiprocessing as mp

        # "spawn": each worker starts clean and makes its own EGL context (none is inherited by fork).
        with mp.get_context("spawn").Pool(int(workers)) as pool:
            for rec in pool.imap(_worker, jobs, chunksize=max(1, min(8, cfg.n // (4 * workers)))):
                records.append(rec)
                bar.update()
    bar.close()
    records.sort(key=lambda r: r["index"])
    splits = split_assignment(cfg.n, cfg.seed, cfg.split_fractions)
    summary = {"n": cfg.n, "splits": {}, "annotation_files": {}}
    ann_id = 1
    coco = {s: {"info": {"description": "jaxhand synthetic tabletop dataset", "version": "1.0"},
                "licenses": [], "images": [], "annotations": [], "categories": coco_categories()} for s in SPLITS}
    for rec in records:
        c = coco[splits[rec["index"]]]
        image_id = rec["index"] + 1
        c["images"].append({"id": image_id, "file_name": rec["file_name"], "width": rec["width"],
                            "height": rec["height"], "depth_file": rec["camera"]["depth"],
                            "camera_file": f"camera/{rec['index']:06d}.json"})
        for a in rec["annotations"]:
            c["annotations"].append({"id": ann_id, "image_id": image_id, **a})
            ann_id += 1
    for s in SPLITS:
        path = os.path.join(out_dir, "annotations", f"{s}.json")
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(coco[s], f)
        os.replace(tmp, path)
        summary["splits"][s] = {"images": len(coco[s]["images"]), "annotations": len(coco[s]["annotations"])}
        summary["annotation_files"][s] = path
    meta = {"config": _config_dict(cfg), "classes": list(CLASSES), "summary": summary,
            "depth_format": cfg.depth_format, "sensor": dataclasses.asdict(sensor_model.preset(cfg.sensor))}
    with open(os.path.join(out_dir, "meta.json"), "w") as f:
        json.dump(meta, f, indent=1)
    return summary


def _config_dict(cfg: DatasetConfig) -> dict:
    return dataclasses.asdict(cfg)


def load_depth(path: str) -> np.ndarray:
    """Depth image [H, W] float32 metres from a file this module wrote (.png uint16 mm or .npy metres).

    Raises: FileNotFoundError, ValueError on an unknown extension or a PNG that is not 16-bit."""
    import cv2

    if not os.path.isfile(path):
        raise FileNotFoundError(path)
    if path.endswith(".npy"):
        return np.load(path).astype(np.float32)
    if path.endswith(".png"):
        mm = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if mm is None or mm.dtype != np.uint16 or mm.ndim != 2:
            raise ValueError(f"{path}: expected a single-channel 16-bit PNG of millimetres")
        return mm.astype(np.float32) / 1000.0
    raise ValueError(f"{path}: unknown depth file type (expected .png or .npy)")
