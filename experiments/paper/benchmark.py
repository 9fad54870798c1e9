"""`tabletop-v1`: the fixed benchmark of the paper study (Tables 3 and 4, soft-NMS against NMS, Figure 5).

    python experiments/paper/benchmark.py --root DATA [--scale gpu|cpu] [--workers 16]

renders the benchmark with ``python -m jaxhand render-dataset`` (skipped when its annotation files exist),
writes the two named test subsets and prints the SHA-256 of every annotation file. Rendering is
deterministic (scene ``i`` comes from ``default_rng([seed, i])``) and the annotations are confined to each
object's projected geometry, so the labels agree across machines: on an H200's EGL and on Mesa's llvmpipe
every box is equal and a mask differs by at most a few edge pixels (``compare_annotations.py``). Those pixels
change the files' checksums, so the checksums in ``experiments/results/paper/summary.json`` name one render,
the one a result was measured on.

Subsets of the test split (whole images, all their annotations):
- ``dense``: images in which two annotated objects' boxes overlap with IoU >= 0.1 (touching and occluding
  objects, the seed's Figures 6 and 7);
- ``small``: images holding an annotated object of COCO's "small" size (visible area < 32 x 32 pixels;
  far objects and cubes, what the conv4_3 fusion is for).

Scales: ``gpu`` is the benchmark itself (2400 scenes of 424 x 512, the Kinect v2's depth resolution, split
1920 / 240 / 240); ``cpu`` is a stand-in small enough for a 2-core machine (240 scenes of 212 x 256, its
own seed), for checking the scripts, never for quoting against the paper.
"""
from __future__ import annotations

import argparse
import glob
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402,F401

SCALES = {
    "gpu": {"name": "tabletop-v1", "seed": 2029, "n": 2400, "height": 424, "width": 512},
    "cpu": {"name": "tabletop-v1-cpu", "seed": 2030, "n": 240, "height": 212, "width": 256},
}
DENSE_IOU = 0.1
SMALL_AREA = 32 * 32
SUBSETS = ("all", "dense", "small")


def annotation_path(root: str, split: str) -> str:
    return os.path.join(root, "annotations", f"{split}.json")


def render(root: str, scale: str = "gpu", workers: int = 1) -> None:
    """Renders the benchmark into ``root`` unless its test annotations are already there."""
    if os.path.isfile(annotation_path(root, "test")):
        return
    b = SCALES[scale]
    cmd = [sys.executable, "-m", "jaxhand", "render-dataset", "--out", root, "--n", str(b["n"]), "--seed",
           str(b["seed"]), "--height", str(b["height"]), "--width", str(b["width"]), "--workers", str(workers),
           "--sensor", "ideal", "--quiet"]  # tabletop-v1 (its checksums) is the ideal render
    subprocess.run(cmd, check=True, stdout=sys.stderr)  # stdout is this script's JSON


def _iou_matrix(boxes: np.ndarray) -> np.ndarray:
    x0 = np.maximum(boxes[:, None, 0], boxes[None, :, 0])
    y0 = np.maximum(boxes[:, None, 1], boxes[None, :, 1])
    x1 = np.minimum(boxes[:, None, 2], boxes[None, :, 2])
    y1 = np.minimum(boxes[:, None, 3], boxes[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    return inter / (area[:, None] + area[None, :] - inter)


def subset_image_ids(coco: dict) -> dict[str, list[int]]:
    """Image ids of each subset of a COCO dict (``all``, ``dense``, ``small``), in the file's order."""
    by_img: dict[int, list[dict]] = {im["id"]: [] for im in coco["images"]}
    for a in coco["annotations"]:
        by_img[a["image_id"]].append(a)
    out = {s: [] for s in SUBSETS}
    for iid, anns in by_img.items():
        out["all"].append(iid)
        if len(anns) >= 2:
            xywh = np.array([a["bbox"] for a in anns], np.float64)
            iou = _iou_matrix(np.c_[xywh[:, :2], xywh[:, :2] + xywh[:, 2:]])
            np.fill_diagonal(iou, 0.0)
            if iou.max() >= DENSE_IOU:
                out["dense"].append(iid)
        if any(a["area"] < SMALL_AREA for a in anns):
            out["small"].append(iid)
    return out


def write_subsets(root: str) -> dict[str, int]:
    """Writes ``annotations/test_dense.json`` and ``test_small.json``; returns each subset's image count."""
    with open(annotation_path(root, "test")) as f:
        coco = json.load(f)
    ids = subset_image_ids(coco)
    for s in ("dense", "small"):
        keep = set(ids[s])
        sub = dict(coco, images=[im for im in coco["images"] if im["id"] in keep],
                   annotations=[a for a in coco["annotations"] if a["image_id"] in keep])
        tmp = annotation_path(root, f"test_{s}") + ".tmp"
        with open(tmp, "w") as f:
            json.dump(sub, f)
        os.replace(tmp, annotation_path(root, f"test_{s}"))
    return {s: len(v) for s, v in ids.items()}


def checksums(root: str) -> dict[str, str]:
    """SHA-256 of each annotation file (train, val, test and the test subsets) present under ``root``."""
    out = {}
    for split in ("train", "val", "test", "test_dense", "test_small"):
        p = annotation_path(root, split)
        if os.path.isfile(p):
            with open(p, "rb") as f:
                out[split] = hashlib.sha256(f.read()).hexdigest()
    return out


def stray_label_stats(root: str) -> dict:
    """How many rendered object labels fell outside their object's projected geometry (and were removed
    from the annotations), over every camera file: a measure of the renderer, 0 on Mesa's llvmpipe."""
    files = sorted(glob.glob(os.path.join(root, "camera", "*.json")))
    objects = affected = pixels = unrecorded = 0
    for p in files:
        with open(p) as f:
            for o in json.load(f)["objects"]:
                objects += 1
                if "stray_pixels" not in o:
                    unrecorded += 1
                    continue
                affected += o["stray_pixels"] > 0
                pixels += o["stray_pixels"]
    return {"images": len(files), "objects": objects, "objects_with_stray_labels": affected,
            "stray_pixels": pixels, "objects_unrecorded": unrecorded}


def describe(root: str, scale: str) -> dict:
    """The benchmark record of summary.json: definition, split sizes, subset sizes, checksums."""
    with open(os.path.join(root, "meta.json")) as f:
        meta = json.load(f)
    with open(annotation_path(root, "test")) as f:
        ids = subset_image_ids(json.load(f))
    return {**SCALES[scale], "scale": scale, "splits": meta["summary"]["splits"],
            "test_subsets": {s: len(v) for s, v in ids.items()}, "dense_iou": DENSE_IOU,
            "small_area": SMALL_AREA, "sha256": checksums(root), "renderer": stray_label_stats(root)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", required=True, help="dataset directory")
    ap.add_argument("--scale", choices=sorted(SCALES), default="gpu")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    a = ap.parse_args(argv)
    render(a.root, a.scale, a.workers)
    write_subsets(a.root)
    print(json.dumps(describe(a.root, a.scale), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
