"""Two renders of the same scenes, annotation by annotation: are the labels the same on both machines?

    python experiments/paper/compare_annotations.py --a ROOT_A --b ROOT_B [--label-a H200] [--label-b CPU]
        [--out FILE.json]

``ROOT_A`` and ``ROOT_B`` are ``render-dataset`` outputs of one seed and size (``ROOT_A`` may hold only the
first scenes: scene ``i`` comes from ``default_rng([seed, i])`` whatever ``--n`` was). Objects are matched by
image file name and ``object_index``; for each pair the script reports the largest difference of the COCO
box coordinates (pixels), the relative difference of the mask areas and the mask IoU (pycocotools' RLE),
and which objects one render annotated and the other did not. The annotation files' checksums differ between
renderers whenever a single edge pixel does; this measures by how much the labels a detector learns from
differ.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402,F401


def annotations_by_file(root: str) -> dict[str, dict[int, dict]]:
    """{image file name: {object_index: COCO annotation}} over every split of a render."""
    out: dict[str, dict[int, dict]] = {}
    for split in ("train", "val", "test"):
        p = os.path.join(root, "annotations", f"{split}.json")
        if not os.path.isfile(p):
            continue
        with open(p) as f:
            coco = json.load(f)
        name = {im["id"]: im["file_name"] for im in coco["images"]}
        for im in coco["images"]:
            out.setdefault(im["file_name"], {})
        for a in coco["annotations"]:
            out[name[a["image_id"]]][a["object_index"]] = a
    if not out:
        raise FileNotFoundError(f"no annotations/{{train,val,test}}.json under {root}")
    return out


def compare(a: dict, b: dict) -> dict:
    """Statistics of the objects of the images present in both renders (see the module docstring)."""
    from pycocotools import mask as M

    files = sorted(set(a) & set(b))
    if not files:
        raise ValueError("the two renders share no image file name: not the same seed and size?")
    box, area, iou, only = [], [], [], []
    for f in files:
        for k in sorted(set(a[f]) | set(b[f])):
            if k not in a[f] or k not in b[f]:
                only.append({"file": f, "object_index": k, "in": "a" if k in a[f] else "b"})
                continue
            x, y = a[f][k], b[f][k]
            box.append(float(np.abs(np.subtract(x["bbox"], y["bbox"])).max()))
            area.append(abs(x["area"] - y["area"]) / max(y["area"], 1.0))
            iou.append(float(M.iou([x["segmentation"]], [y["segmentation"]], [0])[0, 0]))
    box, area, iou = np.array(box), np.array(area), np.array(iou)
    return {"images": len(files), "objects": int(box.size), "objects_in_one_render_only": only,
            "box_max_abs_diff_px": {"max": float(box.max()), "mean": float(box.mean()),
                                    "share_equal": float((box == 0).mean())},
            "area_rel_diff": {"max": float(area.max()), "median": float(np.median(area)),
                              "share_equal": float((area == 0).mean())},
            "mask_iou": {"min": float(iou.min()), "median": float(np.median(iou))}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--a", required=True, help="render-dataset output")
    ap.add_argument("--b", required=True, help="render-dataset output of the same seed and size")
    ap.add_argument("--label-a", default="a")
    ap.add_argument("--label-b", default="b")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    res = {"a": args.label_a, "b": args.label_b, **compare(annotations_by_file(args.a), annotations_by_file(args.b))}
    text = json.dumps(res, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
