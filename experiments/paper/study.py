"""The paper study's cells: every Table 4 variant trained with one recipe, at several seeds, then evaluated.

    python experiments/paper/study.py --data DATA --runs RUNS [--scale gpu|cpu] [--variants ...]
        [--seeds 0 1 2] [--parallel 4] [--deadline-s 540]

A cell is (variant, seed): ``python -m jaxdet train`` with the recipe below into ``RUNS/VARIANT/seedS``
(orbax resumes a cut run), then :func:`evaluate_cell` writes ``result.json`` there. Finished cells (those
with ``result.json``) are skipped, so the study runs in pieces; ``--deadline-s`` stops launching cells
that could not finish in time. ``--parallel`` cells run at once (on one GPU the small models leave it mostly
idle, so several processes share it).

Evaluation of a cell (the test split of the benchmark, ``experiments/paper/benchmark.py``):
- the model's forward runs once per test proposal count (300 by default; the paper variant also at 2000,
  1800, 1000 and 100 for Table 3); the RPN, RoI head and box decoding are shared by every post-processing;
- post-processing (``jaxdet.models.faster_rcnn.postprocess``) under every NMS setting of the study:
  linear soft-NMS (eq. 8) at T = 0.3 (the model's default), 0.5, 0.7, gaussian soft-NMS (sigma 0.5), and
  hard NMS (eq. 7) at 0.3, 0.5, 0.7;
- the 12 COCO metrics (pycocotools) on ``all``, ``dense`` and ``small``, per-class AP, and a paired
  bootstrap of soft-NMS (default) against hard NMS at 0.5 on ``all`` and ``dense``;
- the forward's time per image at batch 1 on this machine's default JAX device.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402,F401
from experiments.paper import benchmark as B  # noqa: E402

PAPER_VARIANT = "c4c5_2fc_s8"
VARIANTS = {
    # Table 4 rows; the fusion variants below the paper's row keep its stride-8 fusion.
    "c4_2fc": {"preset": "vgg16_c4_2fc", "fusion_stride": 16},
    "c5_2fc": {"preset": "vgg16_c5_2fc"},
    "c4c5_2fc_s16": {"preset": "vgg16_c4c5_2fc", "fusion_stride": 16},
    "c4c5_2fc_s8": {"preset": "vgg16_c4c5_2fc", "fusion_stride": 8},
    "c4c5_1fc_s8": {"preset": "vgg16_c4c5_1fc", "fusion_stride": 8},
    "c4c5_fullyconv_s8": {"preset": "vgg16_c4c5_fullyconv", "fusion_stride": 8},
    "c4c5_2fc_s8_half_width": {"preset": "vgg16_c4c5_2fc", "fusion_stride": 8, "width_factor": 0.5},
    "c4c5_2fc_s8_no_conv5_3": {"preset": "vgg16_c4c5_2fc", "fusion_stride": 8, "drop_convs": "conv5_3"},
}
CORE_VARIANTS = ("c4_2fc", "c5_2fc", "c4c5_2fc_s16", "c4c5_2fc_s8")
RECIPES = {
    # One recipe for every variant: from scratch (GroupNorm), reduced width, 2000 post-NMS training
    # proposals (the paper's), SGD with warm-up and two decays.
    "gpu": {"width": 0.25, "norm": "group", "head_dim": 256, "roi_op": "align", "min_size": 320,
            "max_size": 400, "anchor_sizes": "24,48,96", "rpn_pre_nms_top_n_train": 4000,
            "rpn_post_nms_top_n_train": 2000, "rpn_pre_nms_top_n_test": 4000, "rpn_post_nms_top_n_test": 300,
            "batch_size": 8, "steps": 1500, "lr": 0.02, "warmup_steps": 150},
    "cpu": {"width": 0.125, "norm": "group", "head_dim": 128, "roi_op": "align", "min_size": 160,
            "max_size": 200, "anchor_sizes": "12,24,48", "rpn_pre_nms_top_n_train": 2000,
            "rpn_post_nms_top_n_train": 2000, "rpn_pre_nms_top_n_test": 2000, "rpn_post_nms_top_n_test": 300,
            "batch_size": 4, "steps": 150, "lr": 0.02, "warmup_steps": 30},
}
TABLE3_PROPOSALS = (2000, 1800, 1000, 300, 100)
NMS_SETTINGS = {
    "soft_linear_0.3": {"nms": "soft", "soft_nms_method": "linear", "soft_nms_threshold": 0.3},
    "soft_linear_0.5": {"nms": "soft", "soft_nms_method": "linear", "soft_nms_threshold": 0.5},
    "soft_linear_0.7": {"nms": "soft", "soft_nms_method": "linear", "soft_nms_threshold": 0.7},
    "soft_gaussian": {"nms": "soft", "soft_nms_method": "gaussian", "soft_nms_sigma": 0.5},
    "hard_0.3": {"nms": "hard", "nms_threshold": 0.3},
    "hard_0.5": {"nms": "hard", "nms_threshold": 0.5},
    "hard_0.7": {"nms": "hard", "nms_threshold": 0.7},
}
DEFAULT_NMS, HARD_REF = "soft_linear_0.3", "hard_0.5"


def train_overrides(variant: str, seed: int, scale: str, extra: tuple[str, ...] = ()) -> tuple[str, list[str]]:
    """(preset, ``--set`` list) of a cell; ``extra`` KEY=VALUE items win (for quick checks, e.g. steps=20)."""
    v = dict(VARIANTS[variant])
    r = dict(RECIPES[scale])
    preset = v.pop("preset")
    r["width"] = r["width"] * v.pop("width_factor", 1.0)
    r.update(v)
    r.update(seed=seed, checkpoint_every=500, log_every=100, progress="false")
    return preset, [f"{k}={val}" for k, val in r.items()] + list(extra)


def cell_dir(runs: str, variant: str, seed: int) -> str:
    return os.path.join(runs, variant, f"seed{seed}")


def run_cell(data: str, runs: str, variant: str, seed: int, scale: str, env: dict, extra=()) -> dict:
    """Trains (or resumes) and evaluates one cell in subprocesses; returns its timing record."""
    d = cell_dir(runs, variant, seed)
    os.makedirs(d, exist_ok=True)
    preset, sets = train_overrides(variant, seed, scale, tuple(extra))
    t0 = time.time()
    with open(os.path.join(d, "train.log"), "a") as log:
        if not os.path.isfile(os.path.join(d, "work", "model", "meta.json")):
            subprocess.run([sys.executable, "-m", "jaxdet", "train", "--preset", preset,
                            "--train", B.annotation_path(data, "train"), "--images-root",
                            os.path.join(data, "images"), "--workdir", os.path.join(d, "work"), "--set", *sets],
                           check=True, stdout=log, stderr=subprocess.STDOUT, env=env)
        t1 = time.time()
        subprocess.run([sys.executable, os.path.abspath(__file__), "--eval-cell", d, "--data", data,
                        "--scale", scale, "--variant", variant],
                       check=True, stdout=log, stderr=subprocess.STDOUT, env=env)
    return {"cell": f"{variant}/seed{seed}", "train_s": t1 - t0, "eval_s": time.time() - t1}


# ------------------------------------------------------------------------------------------------------
# Evaluation of one trained cell


def _forward_fn(model):
    """jit: (state, images [B,H,W,3] normalized, image_hw [B,2]) -> the head outputs postprocess takes."""
    import jax
    from flax import nnx

    graphdef = nnx.graphdef(model)

    def run(state, images, hw):
        m = nnx.merge(graphdef, state)
        fmap = m.features(images)
        obj, dl = m.rpn(fmap)
        rois, valid = m.propose(obj, dl, m.anchors(fmap.shape[1:3]), hw, training=False)
        logits, deltas = m.head(fmap, rois)
        return logits, deltas, rois, valid

    return jax.jit(run)


def _prepare(ds, cfg):
    """Every test image resized into its bucket: list of (padded, scale, hw, original_hw) per image."""
    import cv2

    from jaxdet.data import transforms as T

    out = []
    for rec in ds.records:
        im = cv2.cvtColor(cv2.imread(rec.path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        padded, scale, hw = T.resize_to_bucket(im, cfg.min_size, cfg.max_size, cfg.shape_buckets)
        out.append((padded, scale, hw, im.shape[:2]))
    return out


def _head_outputs(model, prepared, batch: int = 8):
    """Head outputs of every image (batches of one bucket shape; the last batch padded)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    fwd = _forward_fn(model)
    state = nnx.state(model)
    outs = [None] * len(prepared)
    groups: dict = {}
    for i, p in enumerate(prepared):
        groups.setdefault(p[0].shape[:2], []).append(i)
    for shape, idxs in groups.items():
        for s in range(0, len(idxs), batch):
            chunk = idxs[s:s + batch]
            imgs = np.zeros((batch, *shape, 3), np.float32)
            hw = np.tile(np.asarray([shape], np.float32), (batch, 1))
            for j, i in enumerate(chunk):
                imgs[j], hw[j] = prepared[i][0], prepared[i][2]
            res = fwd(state, jnp.asarray(imgs), jnp.asarray(hw))
            res = jax.device_get(res)
            for j, i in enumerate(chunk):
                outs[i] = (tuple(r[j] for r in res), hw[j])
    return outs


def _postprocess_all(cfg, heads, prepared):
    """Per-image detections (original pixels) of ``postprocess`` under ``cfg``."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxdet.data import transforms as T
    from jaxdet.models.faster_rcnn import postprocess

    post = jax.jit(lambda lg, dl, ro, va, hw: postprocess(cfg, lg, dl, ro, va, hw))
    dets = []
    for (h, hw), p in zip(heads, prepared):
        o = jax.device_get(post(*(jnp.asarray(x)[None] for x in h), jnp.asarray(hw)[None]))
        n = int(o["num"][0])
        dets.append({"boxes": T.unscale_boxes(np.asarray(o["boxes"][0, :n]), p[1], p[3]),
                     "scores": np.asarray(o["scores"][0, :n]), "labels": np.asarray(o["labels"][0, :n])})
    return dets


def _time_forward(model, prepared, reps: int = 20) -> float:
    """Median ms per image of the whole detector (forward + default post-processing) at batch 1."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    graphdef, state = nnx.graphdef(model), nnx.state(model)
    run = jax.jit(lambda s, im, hw: nnx.merge(graphdef, s).detect_batch(im, hw))
    im = jnp.asarray(prepared[0][0][None])
    hw = jnp.asarray(np.asarray([prepared[0][2]], np.float32))
    jax.block_until_ready(run(state, im, hw))
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(run(state, im, hw))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts) * 1e3)


def _draw_pairs(d: str, ds, gt: dict, dense_ids, kept: dict, names, n: int = 3, min_score: float = 0.3) -> None:
    """``d/dense_soft_vs_hard_{k}.png``: hard NMS (left) and soft-NMS (right) on the first ``n`` dense test
    images with the most ground-truth objects (detections scoring >= ``min_score``), the seed's Figures 6-7."""
    import cv2
    import numpy as np

    from jaxdet.visualize import draw_detections

    count = {i: 0 for i in dense_ids}
    for a in gt["annotations"]:
        if a["image_id"] in count:
            count[a["image_id"]] += 1
    cat = {c["id"]: k for k, c in enumerate(gt["categories"])}
    by_id = {r.image_id: r for r in ds.records}
    for k, iid in enumerate(sorted(count, key=lambda i: (-count[i], i))[:n]):
        im = cv2.cvtColor(cv2.imread(by_id[iid].path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        panels = []
        for name in (HARD_REF, DEFAULT_NMS):
            rs = [r for r in kept[name] if r["image_id"] == iid and r["score"] >= min_score]
            boxes = np.array([[r["bbox"][0], r["bbox"][1], r["bbox"][0] + r["bbox"][2], r["bbox"][1] + r["bbox"][3]]
                              for r in rs], np.float32).reshape(-1, 4)
            panel = draw_detections(im, boxes, [r["score"] for r in rs], [cat[r["category_id"]] for r in rs], names)
            cv2.putText(panel, name, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 2, cv2.LINE_AA)
            panels.append(panel)
        cv2.imwrite(os.path.join(d, f"dense_soft_vs_hard_{k}.png"), cv2.cvtColor(np.hstack(panels), cv2.COLOR_RGB2BGR))


def evaluate_cell(d: str, data: str, scale: str, variant: str) -> dict:
    """Writes ``d/result.json`` (see the module docstring) and returns it."""
    import jax
    import numpy as np
    from flax import nnx

    from jaxdet import bootstrap
    from jaxdet.checkpoint import load_model
    from jaxdet.data.coco import load_coco
    from jaxdet.evaluate import coco_metrics, detections_to_coco_results

    with jax.default_prng_impl("unsafe_rbg"):
        model, meta = load_model(os.path.join(d, "work", "model"))
    names = tuple(meta["class_names"])
    gt_path = B.annotation_path(data, "test")
    ds = load_coco(gt_path, os.path.join(data, "images"), class_names=names)
    with open(gt_path) as f:
        gt = json.load(f)
    subsets = B.subset_image_ids(gt)
    prepared = _prepare(ds, model.config)
    base_cfg = model.config
    counts = TABLE3_PROPOSALS if variant == PAPER_VARIANT else (base_cfg.rpn_post_nms_top_n_test,)
    result = {"variant": variant, "scale": scale, "config": base_cfg.to_dict(), "device": jax.devices()[0].device_kind,
              "by_proposals": {}, "nms": {}, "bootstrap": {}}

    def metrics(res, subset):
        keep = set(subsets[subset])
        sub_gt = dict(gt, images=[im for im in gt["images"] if im["id"] in keep],
                      annotations=[a for a in gt["annotations"] if a["image_id"] in keep])
        return coco_metrics(sub_gt, [r for r in res if r["image_id"] in keep], class_names=names)

    for n in counts:
        # The pre-NMS count is raised with the post-NMS one so that it never caps the proposals kept.
        model_n, _ = (model, None) if n == base_cfg.rpn_post_nms_top_n_test else \
            load_model(os.path.join(d, "work", "model"), rpn_post_nms_top_n_test=int(n),
                       rpn_pre_nms_top_n_test=max(base_cfg.rpn_pre_nms_top_n_test, 2 * int(n)))
        heads = _head_outputs(model_n, prepared)
        if n != base_cfg.rpn_post_nms_top_n_test:
            res = detections_to_coco_results(ds, _postprocess_all(model_n.config, heads, prepared))
            result["by_proposals"][str(n)] = metrics(res, "all")["coco"]
            continue
        kept = {}
        for name, over in NMS_SETTINGS.items():
            res = detections_to_coco_results(ds, _postprocess_all(base_cfg.replace(**over), heads, prepared))
            result["nms"][name] = {s: metrics(res, s) for s in (B.SUBSETS if name == DEFAULT_NMS else ("all", "dense"))}
            if name in (DEFAULT_NMS, HARD_REF):
                kept[name] = res
        result["by_proposals"][str(n)] = result["nms"][DEFAULT_NMS]["all"]["coco"]
        if variant == PAPER_VARIANT and d.rstrip("/").endswith("seed0"):
            _draw_pairs(d, ds, gt, subsets["dense"], kept, names)
        gt_named = dict(gt, info={}, licenses=[])
        for s in ("all", "dense"):
            result["bootstrap"][s] = bootstrap.paired_bootstrap(gt_named, kept[DEFAULT_NMS], kept[HARD_REF],
                                                                n_boot=500, seed=0, image_ids=subsets[s])
    result["ms_per_image_batch1"] = _time_forward(model, prepared)
    result["params"] = int(sum(np.size(x) for x in jax.tree.leaves(nnx.state(model, nnx.Param))))
    result["model_bytes"] = sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in
                                os.walk(os.path.join(d, "work", "model")) for f in fs)
    tmp = os.path.join(d, "result.json.tmp")
    with open(tmp, "w") as f:
        json.dump(result, f)
    os.replace(tmp, os.path.join(d, "result.json"))
    return result


def time_variants_here(scale: str, variants, reps: int = 10) -> dict:
    """ms per image (batch 1, whole detector, median of ``reps``) of every variant's architecture with random
    weights on this machine's default JAX device; the input is one Kinect-sized frame (424 x 512) resized by
    the recipe, as the cells' test images are. Weights do not change the work, except the number of boxes
    that reach NMS, which is capped by the recipe's proposal and detection counts."""
    import platform

    import jax
    import numpy as np
    from flax import nnx

    import jaxdet
    from jaxdet.data import transforms as T
    from jaxdet.train_config import apply_overrides, default_config

    frame = np.random.default_rng(0).integers(0, 256, (424, 512, 3), dtype=np.uint8)
    out = {"device": jax.devices()[0].device_kind, "cpu": platform.processor() or platform.machine(),
           "cores": os.cpu_count(), "ms_per_image": {}}
    for v in variants:
        preset, sets = train_overrides(v, 0, scale)
        cfg = apply_overrides(default_config(preset), [x for x in sets if not x.startswith(("progress", "log_every"))]).model
        model = jaxdet.build(cfg, 6, nnx.Rngs(0))
        model.eval()
        padded, _, hw = T.resize_to_bucket(frame, cfg.min_size, cfg.max_size, cfg.shape_buckets)
        prepared = [(padded, 1.0, hw, frame.shape[:2])]
        out["ms_per_image"][v] = _time_forward(model, prepared, reps)
        print(v, f"{out['ms_per_image'][v]:.1f} ms", flush=True)
    return out


# ------------------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", help="benchmark directory (experiments/paper/benchmark.py)")
    ap.add_argument("--runs", help="directory of the cells")
    ap.add_argument("--scale", choices=sorted(RECIPES), default="gpu")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--parallel", type=int, default=1, help="cells at once")
    ap.add_argument("--deadline-s", type=float, default=0.0, help="launch no cell after this many seconds (0: none)")
    ap.add_argument("--cell-s", type=float, default=0.0, help="expected seconds per cell, for --deadline-s")
    ap.add_argument("--extra", nargs="*", default=[], metavar="KEY=VALUE",
                    help="more jaxdet train --set items, winning over the recipe (quick checks only)")
    ap.add_argument("--time-here", metavar="OUT.json",
                    help="only time every variant's detector (random weights) on this machine and write OUT.json")
    ap.add_argument("--eval-cell", help=argparse.SUPPRESS)
    ap.add_argument("--variant", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.time_here:
        res = time_variants_here(a.scale, a.variants)
        with open(a.time_here, "w") as f:
            json.dump(res, f, indent=1)
        return 0
    if a.eval_cell:
        evaluate_cell(a.eval_cell, a.data, a.scale, a.variant)
        return 0
    if not a.runs or not a.data:
        ap.error("--data and --runs are required")
    # Seed-major: every variant's first seed compiles its programs into the shared compilation cache, the
    # later seeds of that variant (the same programs, other weights) load them. The feature-map variants
    # lead each seed.
    order = [v for v in a.variants if v in CORE_VARIANTS] + [v for v in a.variants if v not in CORE_VARIANTS]
    cells = [(v, s) for s in a.seeds for v in order
             if not os.path.isfile(os.path.join(cell_dir(a.runs, v, s), "result.json"))]
    env = dict(os.environ)
    # Compiling (with GPU autotuning) dominates a short cell when several processes share the card.
    env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.abspath(a.runs), ".jax_cache"))
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    if a.parallel > 1:
        env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    t0 = time.time()

    def job(c):
        if a.deadline_s and time.time() - t0 + a.cell_s > a.deadline_s:
            return {"cell": f"{c[0]}/seed{c[1]}", "skipped": "deadline"}
        print(json.dumps({"cell": f"{c[0]}/seed{c[1]}", "started_s": round(time.time() - t0, 1)}), flush=True)
        try:
            r = run_cell(a.data, a.runs, c[0], c[1], a.scale, env, a.extra)
        except subprocess.CalledProcessError as e:
            r = {"cell": f"{c[0]}/seed{c[1]}", "failed": str(e)}
        print(json.dumps(r), flush=True)
        return r

    with ThreadPoolExecutor(max(1, a.parallel)) as pool:
        done = list(pool.map(job, cells))
    print(json.dumps({"cells": len(cells), "finished": sum("train_s" in r for r in done),
                      "wall_s": time.time() - t0}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
