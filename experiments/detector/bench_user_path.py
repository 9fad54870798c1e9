"""The detector where users meet it: ``jaxdet.Detector.detect`` on uint8 NumPy images, against the device-only
rate and against torchvision called the way its users call it, one run, one card.

    PYTHONPATH=$PWD python3 experiments/detector/bench_user_path.py [--tiny] [--n=64] [--batch=8]
        [--dtype=bfloat16] [--skip-torch] [--out=FILE.json]

Rows (images/s unless named otherwise; random weights, the class predictor biased as in
``experiments/detector/torch_reference.py`` so post-processing sees 3000 candidates per image):
- ``device_only``: ``detect_batch`` on normalized float32 batches already on the device, each batch launched
  before the previous one is waited for (the headline rate of ``bench_detector.py``);
- ``user_list``: ``Detector(batch_size=B).detect(list of n uint8 [H, W, 3] images)``, the images in host
  memory, results fetched to NumPy (the call a user makes);
- ``user_list_batch_upload``: the same with ``upload="batch"`` (the uint8 batch assembled on the host and
  copied once, on the dispatching thread) instead of the default ``upload="per_image"``;
- ``user_stream_mixed``: ``Detector.detect_stream`` over n images of four sizes in an interleaved order
  (600 x 1000, 1000 x 600, 480 x 640, 600 x 800);
- ``host_float_sync``: the form the user path had before: normalize to float32 on the host, copy, wait for
  the result before preparing the next batch (the same compiled model);
- ``latency_kinect_frame_ms``: one 424 x 512 frame (the Kinect v2's depth resolution, the pipeline's case) through
  ``Detector(batch_size=1).detect``, median ms;
- ``torchvision_user``: torchvision's FasterRCNN on a list of uint8-converted tensors (``torch.from_numpy``,
  ``.to(device)``, ``/ 255``, autocast bf16 when ``--dtype=bfloat16``), outputs fetched with ``.cpu()``;
  ``torchvision_device_only``: the same on float tensors already on the device, outputs left there.
The summary gives user_list / device_only and user_list / torchvision_user. ``--tiny``: the tiny preset at
96 x 128 on whatever device JAX has (a CPU check of the script; no torchvision row unless CUDA).
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402
from experiments.detector import torch_reference  # noqa: E402

ARGS = common.flags()
TINY = "tiny" in ARGS
N = int(ARGS.get("n", 16 if TINY else 64))
B = int(ARGS.get("batch", 8))
DTYPE = ARGS.get("dtype", "bfloat16")
K = 3 if TINY else 80
H, W = (96, 128) if TINY else (600, 1000)
MIXED = [(96, 128), (128, 96), (72, 96), (96, 120)] if TINY else [(600, 1000), (1000, 600), (480, 640), (600, 800)]
FRAME = (424, 512)
emit = common.emitter("bench_user_path.jsonl")


def images(shapes, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in shapes]


def rate(fn, n_images, reps):
    """Images/s of ``fn()`` (which handles ``n_images``): median of ``reps`` timed calls after one warm-up."""
    t = common.time_calls(fn, warmup=1, reps=reps)
    return n_images / t.median


def build_jax():
    import jax
    import jax.numpy as jnp
    from flax import nnx

    import jaxdet

    cfg = jaxdet.get_preset("tiny" if TINY else "vgg16_c4c5_2fc").replace(dtype=DTYPE, score_threshold=0.001)
    model = jaxdet.build(cfg, K, rngs=nnx.Rngs(0))
    model.box_head.cls.kernel[...] = jnp.zeros_like(model.box_head.cls.kernel[...])
    model.box_head.cls.bias[...] = jnp.asarray(torch_reference.class_bias(K))
    model.eval()
    emit(kind="env", part="jax", **common.hardware(), jax_device=str(jax.devices()[0]), dtype=DTYPE, batch=B, n=N)
    return model


def run_jax(res):
    import jax
    import jax.numpy as jnp
    from flax import nnx

    import jaxdet
    from jaxdet.data import transforms as T

    model = build_jax()
    names = [f"c{k}" for k in range(K)]
    det = jaxdet.Detector(model, names, batch_size=B)
    reps = 2 if TINY else 5
    same = images([(H, W)] * N)
    res["user_list"] = rate(lambda: det.detect(same), N, reps)
    emit(kind="result", row="user_list", img_per_s=res["user_list"], image=[H, W])
    det_batch = jaxdet.Detector(model, names, batch_size=B, upload="batch")
    res["user_list_batch_upload"] = rate(lambda: det_batch.detect(same), N, reps)
    emit(kind="result", row="user_list_batch_upload", img_per_s=res["user_list_batch_upload"], image=[H, W])
    mixed = images([MIXED[i % len(MIXED)] for i in range(N)], seed=1)
    res["user_stream_mixed"] = rate(lambda: list(det.detect_stream(mixed)), N, reps)
    emit(kind="result", row="user_stream_mixed", img_per_s=res["user_stream_mixed"], sizes=MIXED)

    # Device-only: the same compiled detector body on device-resident normalized batches, pipelined.
    padded, _, hw = T.resize_to_bucket(same[0], det.min_size, det.max_size, det.buckets)
    x = jnp.asarray(np.stack([padded] * B))
    hws = jnp.asarray(np.tile(np.asarray([hw], np.float32), (B, 1)))
    fwd = jax.jit(lambda st, x, h: nnx.merge(det._graphdef, st).detect_batch(x, h))

    def device_only():
        outs = [fwd(det._state, x, hws) for _ in range(N // B)]
        jax.block_until_ready(outs)

    res["device_only"] = rate(device_only, (N // B) * B, reps)
    emit(kind="result", row="device_only", img_per_s=res["device_only"], padded=list(padded.shape[:2]))

    def host_float_sync():
        out = []
        for s in range(0, N, B):
            batch = np.zeros((B, *padded.shape), np.float32)
            hwb = np.tile(np.asarray([hw], np.float32), (B, 1))
            for j, im in enumerate(same[s:s + B]):
                batch[j], _, hwb[j] = T.resize_to_bucket(im, det.min_size, det.max_size, det.buckets)
            out.append(jax.device_get(fwd(det._state, jnp.asarray(batch), jnp.asarray(hwb))))
        return out

    res["host_float_sync"] = rate(host_float_sync, N, reps)
    emit(kind="result", row="host_float_sync", img_per_s=res["host_float_sync"])

    one = jaxdet.Detector(model, names, batch_size=1)
    frame = images([FRAME], seed=2)[0]
    t = common.time_calls(lambda: one.detect(frame), warmup=2, reps=10 if TINY else 50)
    res["latency_kinect_frame_ms"] = t.median * 1e3
    emit(kind="result", row="latency_kinect_frame_ms", **t.as_dict(), frame=list(FRAME))


def run_torch(res):
    try:
        import torch
    except ImportError as e:
        emit(kind="skipped", what="torchvision", reason=str(e))
        return
    if not torch.cuda.is_available():
        emit(kind="skipped", what="torchvision", reason="no CUDA")
        return
    dev = torch.device("cuda")
    torch.backends.cudnn.benchmark = True
    model = torch_reference.vgg16_faster_rcnn(K, H, W, dev).eval()
    same = images([(H, W)] * N)
    reps = 5

    def user():
        out = []
        for s in range(0, N, B):
            ims = [torch.from_numpy(im).to(dev).permute(2, 0, 1).float() / 255 for im in same[s:s + B]]
            with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=DTYPE == "bfloat16"):
                dets = model(ims)
            out.append([{k: v.cpu() for k, v in d.items()} for d in dets])
        return out

    res["torchvision_user"] = rate(user, N, reps)
    emit(kind="result", row="torchvision_user", img_per_s=res["torchvision_user"], torch=torch.__version__)
    xs = [torch.rand(3, H, W, device=dev) for _ in range(B)]

    def device_only():
        for _ in range(N // B):
            with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=DTYPE == "bfloat16"):
                model(xs)
        torch.cuda.synchronize()

    res["torchvision_device_only"] = rate(device_only, (N // B) * B, reps)
    emit(kind="result", row="torchvision_device_only", img_per_s=res["torchvision_device_only"])


def main() -> int:
    res: dict = {}
    t0 = time.time()
    run_jax(res)
    if "skip-torch" not in ARGS:
        run_torch(res)
    summary = {"user_over_device_only": res["user_list"] / res["device_only"],
               "user_over_host_float_sync": res["user_list"] / res["host_float_sync"]}
    if "torchvision_user" in res:
        summary["user_over_torchvision_user"] = res["user_list"] / res["torchvision_user"]
    out = {"hardware": common.hardware(), "dtype": DTYPE, "batch": B, "n": N, "image": [H, W], "rows": res,
           "summary": summary, "wall_s": time.time() - t0}
    emit(kind="summary", **summary)
    if ARGS.get("out"):
        with open(ARGS["out"], "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
