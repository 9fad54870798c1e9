"""``python -m jaxdet {train,eval,detect}``: train on COCO/VOC, evaluate a model, detect objects in images.

    python -m jaxdet train --preset vgg16_c4c5_2fc --train ANN.json --val ANN.json --images-root DIR \\
        --workdir runs/x [--set steps=20000 lr=0.002 ...]
    python -m jaxdet train --voc VOCdevkit/VOC2007 --workdir runs/voc [--voc-val-split test]
    python -m jaxdet train ... --coordinator HOST0:1234 --num-processes 2 --process-id 0   # on host 0
    python -m jaxdet train ... --coordinator HOST0:1234 --num-processes 2 --process-id 1   # on host 1
    python -m jaxdet eval --checkpoint runs/x/model --val ANN.json --images-root DIR --out report.json \\
        [--proposals 2000 1800 1000 300 100] [--voc-metric] [--set nms=hard nms_threshold=0.5 ...]
    python -m jaxdet detect --checkpoint runs/x/model IMAGE_OR_FOLDER... [--glob "*.png"] --out DIR

Errors in the input (missing files, bad annotations, unreadable or truncated images, an empty training set,
bad --set values, a workdir another run holds) print ``error: ...`` and exit with status 2; a diverged training
run (NaN/inf loss) exits with status 3 after naming the step; a training run stopped by SIGINT (Ctrl-C) or
SIGTERM exits 130 / 143 after naming the checkpoint that holds its state (the same command resumes it).

Several hosts: every host runs the same train command with ``--coordinator`` (process 0's address and a free
port), ``--num-processes`` and its own ``--process-id`` (or ``--distributed`` alone where JAX detects the
cluster itself: SLURM, Open MPI, or the ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` /
``JAX_PROCESS_ID`` environment variables), the same data and a shared ``--workdir``; ``batch_size`` is the global
batch over all processes' devices. ``jax.distributed.initialize`` runs before anything touches a device.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

__all__ = ["main", "build_parser"]


def _model_dir(path: str) -> str:
    """Accept a model directory or a training workdir holding ``model/``."""
    if os.path.isfile(os.path.join(path, "meta.json")):
        return path
    if os.path.isfile(os.path.join(path, "model", "meta.json")):
        return os.path.join(path, "model")
    raise FileNotFoundError(f"{path}: no jaxdet model here (expected meta.json, or model/meta.json in a workdir)")


def _load_detector(path, **kwargs):
    """Detector.load with the throw-away initial weights drawn by the rbg PRNG: they are replaced by the stored
    ones at once, and rbg's initializers compile several times faster than threefry's on CPU."""
    import jax

    from jaxdet.detector import Detector

    with jax.default_prng_impl("unsafe_rbg"):
        return Detector.load(path, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m jaxdet", description="Faster R-CNN (VGG16, conv4_3+conv5_3 "
                                 "fusion, soft-NMS) in JAX: train, evaluate, detect.")
    sub = ap.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train a detector (resumes when WORKDIR has checkpoints)")
    t.add_argument("--preset", default="vgg16_c4c5_2fc", help="model preset (jaxdet.presets())")
    t.add_argument("--train", help="COCO-format training annotations (json)")
    t.add_argument("--val", help="COCO-format validation annotations, evaluated at the end")
    t.add_argument("--images-root", help="directory the training images' file_name is relative to")
    t.add_argument("--val-images-root", help="same for --val (default: --images-root)")
    t.add_argument("--voc", help="PASCAL VOC directory (Annotations/, JPEGImages/, ImageSets/Main/) instead of COCO")
    t.add_argument("--voc-split", default="trainval")
    t.add_argument("--voc-val-split", help="VOC split evaluated at the end (e.g. test)")
    t.add_argument("--workdir", required=True)
    t.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                   help="override any TrainConfig / ModelConfig / TargetConfig field (steps, epochs, batch_size, lr, "
                        "width, norm, min_size, max_size, dtype, checkpoint_every, ...) or ModelConfig.impl field "
                        "(impl.relu_pool=separate, ...)")
    g = t.add_argument_group("several processes (jax.distributed)")
    g.add_argument("--coordinator", metavar="HOST:PORT",
                   help="address of process 0's coordinator (default: $JAX_COORDINATOR_ADDRESS)")
    g.add_argument("--num-processes", type=int, help="processes in the run (default: $JAX_NUM_PROCESSES)")
    g.add_argument("--process-id", type=int, help="this process, 0 .. N-1 (default: $JAX_PROCESS_ID)")
    g.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize even without the three options above (cluster "
                        "auto-detection: SLURM, Open MPI, ...)")

    e = sub.add_parser("eval", help="COCO metrics (+ VOC mAP) of a trained model")
    e.add_argument("--checkpoint", required=True, help="model directory (WORKDIR/model) or a workdir")
    e.add_argument("--val", help="COCO-format annotations")
    e.add_argument("--images-root")
    e.add_argument("--voc", help="PASCAL VOC directory instead of --val")
    e.add_argument("--voc-split", default="test")
    e.add_argument("--out", required=True, help="report json (a .md summary and a per-class AP .png go next to it)")
    e.add_argument("--proposals", type=int, nargs="+", default=[],
                   help="test-time proposal counts to sweep (the seed's Table 3: 2000 1800 1000 300)")
    e.add_argument("--voc-metric", action="store_true", help="also VOC mAP (2007 11-point and area)")
    e.add_argument("--batch-size", type=int, default=4)
    e.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                   help="override a test-time model field (nms=hard, soft_nms_method=gaussian, "
                        "soft_nms_threshold=0.5, nms_threshold=0.7, rpn_post_nms_top_n_test=300, "
                        "score_threshold=0.05, ...; jaxdet.train_config.EVAL_FIELDS) or an implementation field "
                        "(impl.conv1=xla, ...); recorded in the report")

    d = sub.add_parser("detect", help="detect objects in images; writes JSON and drawn images")
    d.add_argument("--checkpoint", required=True, help="model directory (WORKDIR/model) or a workdir")
    d.add_argument("images", nargs="+", help="image files or folders (a folder: its images matching --glob)")
    d.add_argument("--glob", default="*.jpg,*.jpeg,*.png,*.bmp",
                   help="comma list of patterns a folder's images match (default: %(default)s)")
    d.add_argument("--out", required=True, help="output directory")
    d.add_argument("--score-threshold", type=float, default=0.3, help="drawn and written above this score")
    d.add_argument("--skip-unreadable", action="store_true",
                   help="skip images that are missing, undecodable or truncated (counted and listed in "
                        "detections.json) instead of failing on the first one")
    return ap


def _env_int(name):
    v = os.environ.get(name)
    if v is None or v == "":
        return None
    try:
        return int(v)
    except ValueError:
        raise ValueError(f"${name}={v!r} is not an integer") from None


def distributed_args(a) -> dict | None:
    """The ``jax.distributed.initialize`` keyword arguments the train flags (or the JAX_* environment variables)
    ask for, or None for a single-process run. Raises ValueError for inconsistent values (checked before JAX
    starts anything)."""
    coord = a.coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS") or None
    n = a.num_processes if a.num_processes is not None else _env_int("JAX_NUM_PROCESSES")
    pid = a.process_id if a.process_id is not None else _env_int("JAX_PROCESS_ID")
    explicit = a.coordinator is not None or a.num_processes is not None or a.process_id is not None
    if not (explicit or a.distributed):
        return None
    if coord is not None:
        host, sep, port = coord.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"--coordinator must be HOST:PORT, got {coord!r}")
    if n is not None and n < 1:
        raise ValueError(f"--num-processes must be >= 1, got {n}")
    if pid is not None and (pid < 0 or (n is not None and pid >= n)):
        raise ValueError(f"--process-id must be in [0, {n}), got {pid}" if n is not None
                         else f"--process-id must be >= 0, got {pid}")
    if not a.distributed and None in (coord, n, pid):
        missing = [f for f, v in (("--coordinator", coord), ("--num-processes", n), ("--process-id", pid))
                   if v is None]
        raise ValueError(f"a multi-process run needs --coordinator, --num-processes and --process-id "
                         f"(missing {', '.join(missing)}; or --distributed for cluster auto-detection)")
    kw = {k: v for k, v in (("coordinator_address", coord), ("num_processes", n), ("process_id", pid))
          if v is not None}
    # Process 0 exports and evaluates the model after the last step while the others wait for it at JAX's
    # shutdown barrier: give that barrier time for an evaluation (the default is 5 minutes).
    kw["shutdown_timeout_seconds"] = 3600
    return kw


def _cmd_train(a) -> int:
    dist = distributed_args(a)
    if dist is not None:
        import inspect

        import jax

        known = inspect.signature(jax.distributed.initialize).parameters
        jax.distributed.initialize(**{k: v for k, v in dist.items() if k in known})
    from jaxdet.data.coco import load_coco
    from jaxdet.data.voc import load_voc
    from jaxdet.train import train
    from jaxdet.train_config import apply_overrides, default_config

    cfg = apply_overrides(default_config(a.preset), a.overrides)
    val_ds = val_gt = None
    if a.voc:
        train_ds = load_voc(a.voc, a.voc_split)
        if a.voc_val_split:
            val_ds = load_voc(a.voc, a.voc_val_split)
    else:
        if not a.train or not a.images_root:
            raise ValueError("train needs --train ANN.json and --images-root DIR (or --voc DIR)")
        train_ds = load_coco(a.train, a.images_root)
        if a.val:
            val_ds = load_coco(a.val, a.val_images_root or a.images_root, class_names=train_ds.class_names)
            val_gt = a.val
    import jax

    lead = jax.process_index() == 0
    if lead:
        print(f"training {cfg.preset} on {len(train_ds)} images, {train_ds.num_classes} classes; workdir "
              f"{a.workdir}" + (f"; {jax.process_count()} processes, {jax.device_count()} devices"
                                if jax.process_count() > 1 else ""), flush=True)
    res = train(cfg, train_ds, a.workdir, val_ds=val_ds, val_gt=val_gt, log=lambda m: print(m, flush=True))
    if not lead:
        return 0
    summary = {k: res[k] for k in ("start_step", "step", "total_steps", "img_per_s", "data_share", "compile_s",
                                   "model_dir", "devices")}
    summary["last"] = res["last"]
    if res.get("eval"):
        summary["eval"] = res["eval"]["coco"]
    with open(os.path.join(a.workdir, "train_summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    print(json.dumps({k: summary[k] for k in ("step", "total_steps", "img_per_s", "data_share")}), flush=True)
    return 0


def _cmd_eval(a) -> int:
    from jaxdet.checkpoint import read_meta
    from jaxdet.config import ModelConfig
    from jaxdet.data.coco import load_coco
    from jaxdet.data.voc import load_voc
    from jaxdet.evaluate import evaluate_detector, write_report
    from jaxdet.train_config import EVAL_FIELDS, apply_eval_overrides

    path = _model_dir(a.checkpoint)
    meta = read_meta(path)
    names = tuple(meta["class_names"])
    base, overrides = apply_eval_overrides(ModelConfig.from_dict(meta["config"]), a.overrides)
    if a.proposals and "rpn_post_nms_top_n_test" in overrides:
        raise ValueError("give test proposal counts either by --proposals or by --set rpn_post_nms_top_n_test, "
                         "not both")
    if a.voc:
        ds, gt, voc = load_voc(a.voc, a.voc_split, class_names=names), None, True
    else:
        if not a.val or not a.images_root:
            raise ValueError("eval needs --val ANN.json and --images-root DIR (or --voc DIR)")
        ds, gt, voc = load_coco(a.val, a.images_root, class_names=names), a.val, a.voc_metric
    counts = list(a.proposals) or [None]
    dets = {}
    model_over = {k: v for k, v in overrides.items() if not k.startswith("impl.")}
    if len(model_over) < len(overrides):
        model_over["impl"] = base.impl
    for n in counts:
        over = dict(model_over, **({"rpn_post_nms_top_n_test": int(n)} if n else {}))
        dets[n] = _load_detector(path, config_overrides=over, batch_size=a.batch_size)
    report = evaluate_detector(lambda paths, n: dets[n].detect_stream(paths), ds, proposals=a.proposals, voc=voc,
                               gt=gt, progress=True, stream=True)
    report["model"] = path
    # What a rerun needs: the --set values as parsed, and every test-time field as evaluated (before a
    # --proposals sweep, which replaces rpn_post_nms_top_n_test per column).
    report["overrides"] = _jsonable(overrides)
    report["test_config"] = {k: v for k, v in base.to_dict().items() if k in EVAL_FIELDS + ("impl",)}
    paths = write_report(report, a.out)
    print(json.dumps({"coco": report["coco"], **paths}), flush=True)
    return 0


def _jsonable(d: dict) -> dict:
    """Tuples (e.g. buckets) as lists, for the report's JSON."""
    def conv(v):
        return [conv(x) for x in v] if isinstance(v, (tuple, list)) else v
    return {k: conv(v) for k, v in d.items()}


def _expand_images(items, patterns: str) -> list[str]:
    """Image paths of ``items``: a file as given, a folder as its files matching any of the comma-separated
    ``patterns`` (sorted by name, not recursive). ValueError for a folder with none, FileNotFoundError for a
    path that does not exist."""
    import fnmatch

    pats = [p.strip() for p in patterns.split(",") if p.strip()]
    out = []
    for item in items:
        if os.path.isdir(item):
            found = sorted(f for f in os.listdir(item) if os.path.isfile(os.path.join(item, f))
                           and any(fnmatch.fnmatch(f.lower(), p.lower()) for p in pats))
            if not found:
                raise ValueError(f"no image matching {patterns!r} in folder {item}")
            out += [os.path.join(item, f) for f in found]
        elif os.path.exists(item):
            out.append(item)
        else:
            raise FileNotFoundError(f"no such image or folder: {item}")
    return out


def _cmd_detect(a) -> int:
    import cv2
    import numpy as np

    from jaxdet.visualize import draw_detections

    model_dir = _model_dir(a.checkpoint)
    a.images = _expand_images(a.images, a.glob)
    paths, images, skipped = _read_images(a.images, a.skip_unreadable)  # all read first: fail before any work
    det = _load_detector(model_dir, score_threshold=a.score_threshold)
    os.makedirs(a.out, exist_ok=True)
    outs = det.detect(images)
    index = []
    used = set()
    for p, im, o in zip(paths, images, outs):
        stem = os.path.splitext(os.path.basename(p))[0]
        base, k = stem, 1
        while base in used:  # same file name from different folders
            base, k = f"{stem}_{k}", k + 1
        used.add(base)
        rec = {"image": os.path.abspath(p), "width": int(im.shape[1]), "height": int(im.shape[0]),
               "detections": [{"box": [float(v) for v in b], "score": float(s), "label": int(lab), "class_name": n}
                              for b, s, lab, n in zip(o["boxes"], o["scores"], o["labels"], o["class_names"])]}
        with open(os.path.join(a.out, base + ".json"), "w") as f:
            json.dump(rec, f, indent=1)
        drawn = draw_detections(im, o["boxes"], o["scores"], o["labels"], det.class_names)
        cv2.imwrite(os.path.join(a.out, base + ".jpg"), cv2.cvtColor(np.asarray(drawn), cv2.COLOR_RGB2BGR))
        index.append({"image": rec["image"], "json": base + ".json", "drawn": base + ".jpg",
                      "num_detections": len(rec["detections"])})
    with open(os.path.join(a.out, "detections.json"), "w") as f:
        json.dump(index + [{"image": os.path.abspath(p), "skipped": why} for p, why in skipped], f, indent=1)
    print(json.dumps({"out": a.out, "images": len(index), "skipped": len(skipped),
                      "detections": sum(i["num_detections"] for i in index)}), flush=True)
    return 0


def _read_images(paths, skip: bool):
    """Every image of ``paths`` read before any work (``load_image``: a missing, undecodable or truncated file
    raises naming it). With ``skip`` such files are left out instead: returns (paths read, images, [(path,
    reason)] skipped), reporting the count on stderr; ValueError when none is left."""
    from jaxdet.data.loader import load_image

    kept, images, skipped = [], [], []
    for p in paths:
        try:
            images.append(load_image(p))
            kept.append(p)
        except (FileNotFoundError, ValueError) as e:
            if not skip:
                raise
            skipped.append((p, str(e)))
    if skipped:
        print(f"warning: skipped {len(skipped)} of {len(paths)} images that could not be read: "
              + "; ".join(why for _, why in skipped[:3]) + (" ..." if len(skipped) > 3 else ""),
              file=sys.stderr, flush=True)
    if not images:
        raise ValueError(f"none of the {len(paths)} images could be read")
    return kept, images, skipped


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 2 bad input, 3 training diverged, 130 / 143 training stopped by
    SIGINT / SIGTERM with its state checkpointed)."""
    a = build_parser().parse_args(argv)
    from jaxdet.runguard import EXIT_CODES, TrainingInterrupted, WorkdirInUse
    from jaxdet.train import TrainingDiverged

    try:
        return {"train": _cmd_train, "eval": _cmd_eval, "detect": _cmd_detect}[a.command](a)
    except TrainingDiverged as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        return 3
    except TrainingInterrupted as e:
        print(f"interrupted: {e}", file=sys.stderr, flush=True)
        return EXIT_CODES.get(e.signum, 130)
    except (ValueError, FileNotFoundError, WorkdirInUse) as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        return 2
