"""Detector speed: jaxdet's vgg16_c4c5_2fc against torchvision's FasterRCNN configured the same way, one run.

Measures images/s of inference (batch 1 and 8) and of a training step (batch 2 and 8) at 600 x 1000 (both
frameworks pad to 608 x 1024: torchvision's size_divisible=32, jaxdet's shape bucket), float32 and bfloat16,
plus the FLOPs of the whole detector (convs and matmuls, counted analytically; XLA's own count beside it)
and the share of the card's bf16 peak that inference reaches.

torchvision (the reference a user would pick): FasterRCNN with vgg16().features[:-1] (conv5_3, stride 16),
AnchorGenerator((128,256,512) x (0.5,1,2)), RoIPool 7x7 (torchvision.ops.roi_pool, max), a 4096-4096 head with
dropout 0.5, the same proposal settings (pre-NMS 12000/6000, NMS 0.7, post-NMS 2000/1000), 256 anchors and
128 RoIs sampled per image, score threshold 0.001, 100 detections; hard NMS 0.5 (torchvision has no
soft-NMS). bf16 = torch.autocast; fp32 = TF32 allowed for convs and matmuls (cudnn's default, matmul turned
on to match XLA's default on GPU). jaxdet keeps its own defaults (conv4_3+conv5_3 fusion, per-class linear
soft-NMS over the best 2000 (box, class) candidates).

Both detectors are untrained (random weights). So that post-processing sees a realistic load, the class
predictor of both is set to a fixed, input-independent distribution: background and 3 classes at 0.25 each,
the other 77 classes at ~1e-5, i.e. 3 candidate boxes per RoI pass the 0.001 threshold (3000 per image).
A train row's images/s is the mean over 58 steps taken one at a time after the first two (both frameworks, the
same fixed batch; ``img_per_s_first8``: the median of the first 8, what rows before session 21 reported),
because the step changes as the model trains (see train_stretch). ``img_per_s_loop`` beside it: the same 58
steps again from the same state, run the way a training loop runs them (step i launched before step i - 1's
loss is read: ``jaxdet.train``'s loop; torchvision the same way), so the host's dispatch overlaps the device's
work (see train_loop_stretch); its ratio is the ``speedup_loop`` of the summary lines. jaxdet's step index is a
device array made before the timing, as torchvision's inputs are (``--train-args=host``: made per call, as every
train row before session 22; the final plan's ``train_args=host`` row times that once).

Usage:
  PYTHONUNBUFFERED=1 PYTHONPATH=$PWD python3 experiments/detector/bench_detector.py [--tiny] [--budget-s=380]
  (--tiny: CPU check at 96 x 128 with the tiny preset; --part=jax|torch runs one half; --plan=final: batch-8
  inference and train ratios, the train step with conv1-2 frozen in both frameworks (frozen_stages=2: what
  jaxdet's training does by default from ImageNet weights, the paper's fine-tuning recipe), the train step with
  each stage's last ReLU and its pool as two ops (relu_pool=separate, session 22's A/B), the train step with
  conv1_1's weight gradient by XLA / cuDNN instead of jaxdet's Pallas kernel (conv1_1_bwd=xla, session 23),
  inference with conv1_1 by XLA instead of jaxdet's kernel, per-stage costs, fp32, post-NMS 300, RoIAlign, hard
  NMS (session 20's relu_grad / pool_bwd / command-buffer rows are gone: within noise in session 21);
  --plan=train-cb-off: the bf16 train rows with XLA's command buffers off (XLA_FLAGS
  --xla_gpu_enable_command_buffer=); --plan=stages: inference's stage cut alone (trunk, + fusion, + RPN,
  ...); --plan=train-drift: each of 60 bf16 batch-8 train steps timed alone (--sweeps=8:8,8:64,8:64:frozen: the
  RPN NMS's impl.nms_fast_sweeps:nms_remainder_sweeps pairs to run, ":frozen" with conv1-2 frozen; default the
  config's),
  torchvision's bf16 batch-8 train steps as the reference; --plan=train: the training steps alone, batch 8 and 2,
  bf16 and fp32; --plan=train-stages: the batch-8 train step cut into parts (trunk + RPN, head on fixed RoIs,
  proposals, optimizer; each part's time and XLA temp memory; --trunk-ops adds each VGG conv's and pool's
  forward + backward alone (--trunk-ops=conv1: only conv1_1's forms, among them jaxdet.ops.conv3x3_relu's
  kernel, its weight-gradient kernel's launch shapes against XLA's, and the pools; --trunk-ops=conv1_wgrad: the
  weight-gradient sweep alone; --trunk-ops=pools: the pools alone), --proposals the proposal stage with each NMS
  method (and none), --nms-ab the train step with the RPN's NMS forced to fixpoint_unrolled and to
  blocked; --only stops after those; --pool-ab times trunk+RPN and the step with the old reduce_window pool and
  the new one instead of the full cut); --conv-kernel=VARIANT:TILE:WARPS (e.g. rank1:128:4) sets conv1_1's
  kernel form for every row (ModelConfig.impl.conv1_variant / conv1_tile / conv1_warps; --trunk-ops=conv1
  sweeps them); --conv-impl=xla: every row with impl.conv1 = "xla". Variants are model configurations
  (ModelConfig.impl, jaxdet.config.ImplConfig), never patched modules; JSON lines on stdout and in $OUT/bench_detector.jsonl;
  --budget-s: wall-clock budget, measurements past it are skipped)
"""
from __future__ import annotations

import copy
import functools
import json
import os
import subprocess
import sys
import time
import traceback
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402
from experiments.detector import torch_reference  # noqa: E402

ARGS = common.flags()
TINY = "tiny" in ARGS
PART = ARGS.get("part", "all")
PLAN = ARGS.get("plan", "full")  # full: the whole matrix; final: batch-8 ratios, stage costs, variants
BUDGET = float(ARGS.get("budget-s", 380))
T_START = float(ARGS.get("t0", time.time()))
K = 3 if TINY else 80
H, W = (96, 128) if TINY else (600, 1000)
HP, WP = (96, 128) if TINY else (608, 1024)  # padded size both frameworks compute on
INFER_BATCHES = (1, 2) if TINY else (8, 1)
TRAIN_BATCHES = (2,) if TINY else (8, 2)
DTYPES = ("bfloat16", "float32")
G, NGT = 16, 6  # padded / valid ground-truth boxes per image in the train step
PEAK_BF16 = {"H100": 989.4e12, "H200": 989.4e12, "H100 PCIe": 756.0e12, "A100": 312e12}




emit = common.emitter("bench_detector.jsonl")


def left() -> float:
    return BUDGET - (time.time() - T_START)


def guarded(name, fn, need_s):
    if left() < need_s:
        emit(kind="skipped", what=name, reason=f"budget: {left():.0f} s left, needs ~{need_s} s")
        return None
    try:
        return fn()
    except Exception as e:  # one failure must not hide the other numbers
        emit(kind="error", what=name, error=f"{type(e).__name__}: {e}", trace=traceback.format_exc()[-1500:])
        return None


class_bias = torch_reference.class_bias  # background + 3 classes at 0.25 each


def synthetic_gt(b, seed=0):
    rng = np.random.default_rng(seed)
    big = 0.3 * min(H, W)
    xy = rng.uniform(0, [W - big, H - big], size=(b, G, 2))
    wh = rng.uniform(big / 10, big, size=(b, G, 2))
    boxes = np.concatenate([xy, xy + wh], -1).astype(np.float32)
    mask = np.zeros((b, G), bool)
    mask[:, :NGT] = True
    labels = rng.integers(0, K, size=(b, G)).astype(np.int32)
    return boxes, labels, mask


def detector_flops(cfg, hp, wp, rois_per_image, k, trunk_only=False) -> float:
    """2 x multiply-adds of every conv and fc of one image's inference (trunk, fusion, RPN, head) at the
    padded size hp x wp; NMS, RoI pooling and elementwise work are not counted. ``trunk_only``: the 13
    VGG16 convs alone."""
    c = cfg.channels
    ch = [(3, c(64)), (c(64), c(64)), (c(64), c(128)), (c(128), c(128)), (c(128), c(256)), (c(256), c(256)),
          (c(256), c(256)), (c(256), c(512)), (c(512), c(512)), (c(512), c(512)), (c(512), c(512)),
          (c(512), c(512)), (c(512), c(512))]
    stage = [1, 1, 2, 2, 3, 3, 3, 4, 4, 4, 5, 5, 5]
    f = 0.0
    for (ci, co), s in zip(ch, stage):
        h, w = hp // 2 ** (s - 1), wp // 2 ** (s - 1)
        f += 2 * 9 * ci * co * h * w
    if trunk_only:
        return f
    h16, w16 = hp // 16, wp // 16
    cf = c(cfg.fusion_channels) if cfg.features == "c4c5" else c(512)
    if cfg.features == "c4c5":
        f += 2 * 2 * c(512) * cf * h16 * w16
    a = cfg.num_anchors
    f += 2 * 9 * cf * cf * h16 * w16 + 2 * cf * 5 * a * h16 * w16  # RPN
    d, s2 = cfg.head_dim, cfg.roi_size ** 2
    head = 2 * (s2 * cf * d + d * d + d * (k + 1) * 5)
    return f + rois_per_image * head


def card_name():
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                             text=True, timeout=20).stdout.strip()
        return out or "none"
    except Exception:
        return "none"


def peak_for(name):
    for key in ("H100 PCIe", "H200", "H100", "A100"):
        if key in name:
            return PEAK_BF16[key]
    return None


def timeit(fn, reps):
    """Median seconds of ``fn()`` (which waits for its result): each call alone, host dispatch included."""
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


TRAIN_STEPS = 3 if TINY else 58
TRAIN_ARGS = ARGS.get("train-args", "device")  # jaxdet's step index: made on the device beforehand, or per call


def train_stretch(step):
    """Seconds of each of ``TRAIN_STEPS`` calls of ``step()`` (which waits for its step), one at a time, run
    right after the model's first two steps: a train row's rate is the mean over this stretch of training, not
    over a few early steps, because a step's work can change as the model trains (jaxdet's RPN NMS needs more
    sweeps once the RPN's proposals pile up on the objects: session 21 measured the step at 25.6 ms over its
    first steps and 37.3 ms on average over 60 on an H100, before impl.nms_remainder_sweeps = 64)."""
    ts = []
    for _ in range(TRAIN_STEPS):
        t0 = time.perf_counter()
        step()
        ts.append(time.perf_counter() - t0)
    return ts


def train_loop_stretch(launch, fetch):
    """Seconds per step of ``TRAIN_STEPS`` steps run as a training loop runs them: step i is launched, then step
    i - 1's loss is fetched to the host (``fetch``), so one step is in flight while the host logs the last
    (``jaxdet.train``'s loop; the same pattern for torchvision, whose reference loop reads ``loss.item()`` every
    step). The host's dispatch of a step overlaps the device's work on the one before, which the steps one at a
    time (train_stretch) leave on the device's clock: session 21's H100 profile put 1.9-3.1 ms of the
    jaxdet step's 26 ms one at a time there (0.8-0.9 ms with a step in flight). Callers run it over the same
    steps as train_stretch (from the same state), so both rates see the same drift."""
    t0 = time.perf_counter()
    prev = None
    for _ in range(TRAIN_STEPS):
        out = launch()
        if prev is not None:
            fetch(prev)
        prev = out
    fetch(prev)
    return (time.perf_counter() - t0) / TRAIN_STEPS


def pipelined(launch, wait, reps, both=False):
    """Seconds per call of ``reps`` calls of ``launch()`` back to back, then one ``wait(last result)``: the rate
    of a loop that does not wait for each step (a training loop; a stream of batches), where the host's
    dispatch of call i + 1 overlaps the device's work on call i. One untimed round of ``reps`` such calls goes
    first: a cost paid once when calls first overlap (more buffers in flight than the calls one at a time had
    used) stays out of the rate. Session 19's pipelined train steps ran ~10 ms per step slower than one at a
    time: session 21 found the steps slower, not the pipelining (they came after the timed ones, and the step
    slows as the model trains; see train_stretch). ``both``: (first round's seconds per call, the timed round's)."""
    wait(launch())
    rounds = []
    for _ in range(2):
        t0 = time.perf_counter()
        out = None
        for _ in range(reps):
            out = launch()
        wait(out)
        rounds.append((time.perf_counter() - t0) / reps)
    return tuple(rounds) if both else rounds[1]


# ----------------------------------------------------------------------------------------------- jaxdet
def run_jax():
    import jax
    import jax.numpy as jnp
    from flax import nnx

    import jaxdet

    preset = "tiny" if TINY else "vgg16_c4c5_2fc"
    base = jaxdet.get_preset(preset)
    if "conv-impl" in ARGS:  # --conv-impl=xla: every row with conv1_1 by nnx.Conv (cuDNN), not the kernel
        base = base.replace(impl={"conv1": ARGS["conv-impl"]})
    if "conv-kernel" in ARGS:  # --conv-kernel=dot:128:4: the kernel's form, tile and warps for every row
        v, t, w = ARGS["conv-kernel"].split(":")
        base = base.replace(impl={"conv1_variant": v, "conv1_tile": int(t), "conv1_warps": int(w)})
    dev = jax.devices()[0]
    card = card_name()
    emit(kind="env", part="jax", conv_impl=base.impl.conv1, conv_kernel=ARGS.get("conv-kernel", "default"),
         jax=jax.__version__, devices=str(jax.devices()), xla_flags=os.environ.get("XLA_FLAGS", ""),
         device_kind=dev.device_kind, card=card, matmul_precision=str(jax.config.jax_default_matmul_precision))
    make = lambda cfg: jaxdet.build(cfg, K, rngs=nnx.Rngs(0))  # noqa: E731
    t0 = time.time()
    graphdef32, state = nnx.split(nnx.eval_shape(lambda: make(base)))
    state = jax.jit(lambda: nnx.split(make(base))[1])()
    # fixed class distribution (see module docstring)
    model = nnx.merge(graphdef32, state)
    model.box_head.cls.kernel[...] = jnp.zeros_like(model.box_head.cls.kernel[...])
    model.box_head.cls.bias[...] = jnp.asarray(class_bias(K))
    state = nnx.split(model)[1]
    emit(kind="init", seconds=round(time.time() - t0, 2), params=int(sum(x.size for x in jax.tree.leaves(
        nnx.state(model, nnx.Param)))))
    peak = peak_for(card) or peak_for(dev.device_kind)
    rng = np.random.default_rng(0)

    def infer(dtype, b, tag="default", weights_f32=False, compiler_options=None, **over):
        """Inference as ``jaxdet.Detector`` runs it: a bfloat16 model's weights held in bfloat16
        (``jaxdet.cast_for_inference``; bitwise the same detections); ``weights_f32``: float32 weights cast
        on every call instead (the state the model trains with); ``compiler_options``: XLA options for this
        executable."""
        cfg = base.replace(dtype=dtype, **over)
        gd = nnx.split(nnx.eval_shape(lambda: make(cfg)))[0]
        st = state if weights_f32 else jaxdet.cast_for_inference(nnx.merge(gd, state))

        def fwd(st, x, hw):
            m = nnx.merge(gd, st)
            m.eval()
            return m.detect_batch(x, hw)

        fn = jax.jit(fwd)
        x = jnp.asarray(rng.normal(size=(b, HP, WP, 3)).astype(np.float32))
        hw = jnp.asarray(np.tile([[H, W]], (b, 1)).astype(np.float32))
        t0 = time.time()
        compiled = fn.lower(st, x, hw).compile(compiler_options=compiler_options)
        ct = time.time() - t0
        jax.block_until_ready(compiled(st, x, hw))
        jax.block_until_ready(compiled(st, x, hw))
        reps = 3 if TINY else (20 if b >= 8 else 30)
        t = timeit(lambda: jax.block_until_ready(compiled(st, x, hw)), reps)
        tp = pipelined(lambda: compiled(st, x, hw), jax.block_until_ready, reps)
        out = compiled(st, x, hw)
        flops = detector_flops(cfg, HP, WP, cfg.rpn_post_nms_top_n_test, K)
        ips = b / t
        rec = dict(kind="result", impl="jaxdet", mode="inference", dtype=dtype, batch=b, variant=tag,
                   img_per_s=round(ips, 2), ms_per_batch=round(t * 1e3, 3), img_per_s_pipelined=round(b / tp, 2),
                   compile_s=round(ct, 1),
                   gflop_per_img=round(flops / 1e9, 1), tflop_per_s=round(flops * ips / 1e12, 1),
                   mean_dets=float(np.mean(np.asarray(out["num"]))))
        if peak:
            rec["bf16_roofline_fraction"] = round(flops * ips / peak, 3)
        emit(**rec)

    def train_setup(dtype, b, compiler_options=None, **over):
        """The compiled train step and its state: (step(i) -> metrics, compile seconds, which step)."""
        cfg = base.replace(dtype=dtype, **over)
        model = nnx.merge(nnx.split(nnx.eval_shape(lambda: make(cfg)))[0], jax.tree.map(jnp.copy, state))
        model.train()
        gd, params, rng_state, other = nnx.split(model, nnx.Param, nnx.RngState, ...)
        which = "jaxdet.train.make_train_step"
        try:
            import dataclasses

            from jaxdet import train as jtrain
            from jaxdet import train_config as tcm
            tc = dataclasses.replace(tcm.default_config(preset), model=cfg, batch_size=b)
            tx = tcm.make_optimizer(tc, 1000)[0]
            step_fn = jtrain.make_train_step(gd, rng_state, tc, tx, 0)
        except Exception as e:  # E's step not available: the same step from E's targets + losses
            which = f"bench fallback ({type(e).__name__}: {e})"[:200]
            step_fn, tx = fallback_step(gd, rng_state, cfg)
        opt_state = tx.init(params)
        boxes, labels, mask = synthetic_gt(b)
        batch = {"images": jnp.asarray(rng.normal(size=(b, HP, WP, 3)).astype(np.float32)),
                 "image_hw": jnp.asarray(np.tile([[H, W]], (b, 1)).astype(np.float32)),
                 "gt_boxes": jnp.asarray(boxes), "gt_labels": jnp.asarray(labels), "gt_mask": jnp.asarray(mask)}
        fn = jax.jit(step_fn, donate_argnums=(0, 1, 2))
        lr = jnp.float32(1e-3)
        t0 = time.time()
        lowered = fn.lower(params, other, opt_state, batch, jnp.int32(0), lr)
        compiled = lowered.compile(compiler_options=compiler_options)
        ct = time.time() - t0
        carry = [params, other, opt_state]
        # Every step's index already on the device, as torchvision's inputs are (TRAIN_ARGS = "device"); "host":
        # jnp.int32(i) made per call, a host-to-device copy the step waits for when steps run one at a time (session
        # 21's profile: ~1-2.5 ms of the 3.1 ms the GPU sat idle per step were gaps around that copy and the
        # executable's first copies, 0.6 ms with the index on the device even when pipelined)
        idx = jax.block_until_ready([jnp.int32(i) for i in range(1001)]) if TRAIN_ARGS == "device" else None

        def step(i):
            p, o, s, m = compiled(carry[0], carry[1], carry[2], batch, idx[i] if idx else jnp.int32(i), lr)
            carry[:] = [p, o, s]
            return m

        # a copy of the train state now, and a function that makes the next step start from it again (the
        # step donates its state, so the copy is taken fresh and used once)
        step.snapshot = lambda: jax.block_until_ready(jax.tree.map(jnp.copy, list(carry)))
        step.restore = lambda snap: carry.__setitem__(slice(None), snap)
        return step, ct, which

    def train(dtype, b, tag="default", compiler_options=None, **over):
        step, ct, which = train_setup(dtype, b, compiler_options, **over)
        jax.block_until_ready(step(0))
        jax.block_until_ready(step(1))
        reps = 2 if TINY else (8 if b >= 8 else 10)
        snap = step.snapshot()
        counter = iter(range(2, 1000))
        ts = train_stretch(lambda: jax.block_until_ready(step(next(counter))))
        t = float(np.mean(ts))
        step.restore(snap)  # the same steps again (same state, same step indices), as jaxdet.train runs them
        counter = iter(range(2, 1000))
        tl = train_loop_stretch(lambda: step(next(counter)), lambda m: float(m["loss"]))
        tp0, tp = pipelined(lambda: step(next(counter)), jax.block_until_ready, reps, both=True)
        m = jax.device_get(step(999))
        emit(kind="result", impl="jaxdet", mode="train", dtype=dtype, batch=b, variant=tag, img_per_s=round(b / t, 2),
             ms_per_step=round(t * 1e3, 2), ms_max=round(max(ts) * 1e3, 2),
             img_per_s_first8=round(b / float(np.median(ts[:8])), 2), img_per_s_loop=round(b / tl, 2),
             ms_per_step_loop=round(tl * 1e3, 2), img_per_s_pipelined=round(b / tp, 2),
             img_per_s_pipelined_first_round=round(b / tp0, 2), compile_s=round(ct, 1),
             train_step=which,
             loss=float(m["loss"]), finite=bool(np.isfinite(float(m["loss"]))))

    def train_drift(dtype, b, tag, steps, **over):
        """``steps`` train steps one at a time from the same start: each step's milliseconds, in order (does the
        step get slower as the random-weight model trains on the fixed batch?)."""
        step, ct, which = train_setup(dtype, b, **over)
        ms = []
        for i in range(steps):
            t0 = time.perf_counter()
            m = jax.block_until_ready(step(i))
            ms.append(round((time.perf_counter() - t0) * 1e3, 2))
        mean = float(np.mean(ms[1:]))
        emit(kind="train_drift", impl="jaxdet", dtype=dtype, batch=b, variant=tag, ms_mean=round(mean, 2),
             img_per_s_mean=round(b / mean * 1e3, 2), ms_first10=round(float(np.mean(ms[1:11])), 2),
             ms_max=max(ms[1:]), ms_per_step=ms[1:], loss_last=float(m["loss"]), compile_s=round(ct, 1))

    def stages(dtype, b, **over):
        """Cumulative prefixes of detect_batch, each jitted alone: their differences are the stage costs."""
        from jaxdet.models.heads import roi_features

        cfg = base.replace(dtype=dtype, **over)
        gd = nnx.split(nnx.eval_shape(lambda: make(cfg)))[0]
        x = jnp.asarray(rng.normal(size=(b, HP, WP, 3)).astype(np.float32))
        hw = jnp.asarray(np.tile([[H, W]], (b, 1)).astype(np.float32))

        def upto(n):
            def f(st, x, hw):
                m = nnx.merge(gd, st)
                m.eval()
                if n == -1:  # the VGG16 trunk alone (conv4_3 and conv5_3, no fusion)
                    out = m.backbone(x)
                    return out["conv4_3"], out["conv5_3"]
                fmap = m.features(x)
                if n == 0:
                    return fmap
                obj, dl = m.rpn(fmap)
                props, valid = m.propose(obj, dl, m.anchors(fmap.shape[1:3]), hw, training=False)
                if n == 1:
                    return props, valid
                pooled = roi_features(m.config, fmap, props)
                if n == 2:
                    return pooled
                lg, dd = m.box_head(pooled)
                if n == 3:
                    return lg, dd
                return m.detect_batch(x, hw)
            return jax.jit(f)

        names = ["backbone", "+fusion", "+rpn+proposals(nms)", "+roi_pool", "+box_head", "+postprocess(soft-nms)"]
        st = jaxdet.cast_for_inference(nnx.merge(gd, state))  # as infer() and jaxdet.Detector
        prev = 0.0
        for n, name in enumerate(names, start=-1):
            if left() < 12:
                emit(kind="skipped", what=f"stage {name}", reason="budget")
                return
            fn = jax.jit(upto(n)).lower(st, x, hw).compile()
            jax.block_until_ready(fn(st, x, hw))
            t = timeit(lambda: jax.block_until_ready(fn(st, x, hw)), 3 if TINY else 10)
            extra = {}
            if n == -1:  # the trunk's own rate, against the issue's bare-trunk figure (61% of an H200's peak)
                tf = detector_flops(cfg, HP, WP, 0, K, trunk_only=True) * b / t / 1e12
                extra = dict(trunk_tflop_per_s=round(tf, 1))
                if peak:
                    extra["trunk_roofline_fraction"] = round(tf * 1e12 / peak, 3)
            emit(kind="stage", impl="jaxdet", dtype=dtype, batch=b, upto=name, ms_cumulative=round(t * 1e3, 3),
                 ms_stage=round((t - prev) * 1e3, 3), **extra)
            prev = t

    # The trunk's 2x2 max pool for --pool-ab: "mask" (jaxdet.ops.max_pool_2x2's elementwise backward, the
    # default) or "lax" (reduce_window, whose gradient is XLA's select_and_scatter: what the trunk used before),
    # as model configurations
    pool_impl = {"mask": {"pool_bwd": "slices"}, "lax": {"pool_bwd": "xla"}}

    def with_global(name, value, fn):
        """Runs ``fn()`` with this script's global ``name`` set to ``value``."""
        old = globals()[name]
        globals()[name] = value
        try:
            return fn()
        finally:
            globals()[name] = old

    def trunk_ops(dtype, b):
        """Forward + backward (input and weight gradients) of each VGG16 conv and pool at its batch-b shape."""
        dt = jnp.bfloat16 if dtype == "bfloat16" else jnp.float32
        hw = [(HP, WP), (HP // 2, WP // 2), (HP // 4, WP // 4), (HP // 8, WP // 8), (HP // 16, WP // 16)]
        convs = [(1, 3, 64), (1, 64, 64), (2, 64, 128), (2, 128, 128), (3, 128, 256), (3, 256, 256), (3, 256, 256),
                 (4, 256, 512), (4, 512, 512), (4, 512, 512), (5, 512, 512), (5, 512, 512), (5, 512, 512)]

        def conv(x, w):
            return jax.lax.conv_general_dilated(x, w, (1, 1), ((1, 1), (1, 1)),
                                                dimension_numbers=("NHWC", "HWIO", "NHWC"))

        for n, (st, ci, co) in enumerate(convs):
            if left() < 20:
                return
            if ARGS.get("trunk-ops") in ("conv1", "conv1_wgrad", "pools"):   # conv1_1 and / or the pools alone
                break
            h, w = hw[st - 1]
            x = jnp.asarray(rng.normal(size=(b, h, w, ci)), dt)
            k = jnp.asarray(rng.normal(size=(3, 3, ci, co)) * 0.05, dt)
            g = jnp.ones((b, h, w, co), dt)
            fwd = jax.jit(conv)
            both = jax.jit(lambda x, k, g: jax.vjp(conv, x, k)[1](g))
            wonly = jax.jit(lambda x, k, g: jax.vjp(lambda k_: conv(x, k_), k)[1](g))
            rec = {}
            for tag, fn, args in (("fwd", fwd, (x, k)), ("bwd_dx_dw", both, (x, k, g)), ("bwd_dw", wonly, (x, k, g))):
                jax.block_until_ready(fn(*args))
                rec[tag] = timeit(lambda: jax.block_until_ready(fn(*args)), 10) * 1e3
            fl = 2 * 9 * ci * co * h * w * b
            emit(kind="trunk_op", dtype=dtype, batch=b, op=f"conv{n + 1} {ci}->{co} @{h}x{w}",
                 fwd_ms=round(rec["fwd"], 3), bwd_dx_dw_ms=round(rec["bwd_dx_dw"], 3), bwd_dw_ms=round(rec["bwd_dw"], 3),
                 fwd_tflops=round(fl / rec["fwd"] / 1e9, 1), bwd_tflops=round(2 * fl / rec["bwd_dx_dw"] / 1e9, 1))
        # conv1_1 (3 input channels: cuDNN's worst case) computed other ways; fwd and fwd + weight gradient
        # (what a train step needs: the image gets no gradient)
        if ARGS.get("trunk-ops") == "pools":
            return pools(dt, b, hw)
        wgrad_only = ARGS.get("trunk-ops") == "conv1_wgrad"
        x = jnp.asarray(rng.normal(size=(b, HP, WP, 3)), dt)
        k = jnp.asarray(rng.normal(size=(3, 3, 3, 64)) * 0.1, dt)

        def padc(n):
            return lambda x, k: conv(jnp.pad(x, ((0, 0), (0, 0), (0, 0), (0, n - 3))),
                                     jnp.pad(k, ((0, 0), (0, 0), (0, n - 3), (0, 0))))

        def im2col(x, k):
            xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
            cols = [xp[:, i:i + x.shape[1], j:j + x.shape[2]] for i in range(3) for j in range(3)]
            pat = jnp.concatenate(cols + [jnp.zeros_like(x[..., :1])] * 5, axis=-1)          # 27 -> 32
            km = jnp.concatenate([k.reshape(27, -1), jnp.zeros((5, k.shape[-1]), k.dtype)], 0)
            return jnp.einsum("bhwk,kc->bhwc", pat, km, preferred_element_type=jnp.float32).astype(x.dtype)

        from jaxdet.ops import conv3x3_relu

        def fused(x, k):  # jaxdet.ops.conv3x3_relu without its ReLU: the Pallas kernel on a GPU
            return conv3x3_relu(x, k, jnp.zeros((k.shape[-1],), k.dtype), relu=False)

        ref = jax.jit(conv)(x, k)
        for tag, f in () if wgrad_only else (("direct", conv), ("pallas", fused), ("pad4", padc(4)),
                                             ("pad8", padc(8)), ("pad16", padc(16)), ("im2col32", im2col)):
            if left() < 15:
                return
            fwd = jax.jit(f)
            dw = jax.jit(lambda x, k, _f=f: jax.vjp(lambda k_: _f(x, k_), k)[1](jnp.ones_like(ref))[0])
            err = float(jnp.max(jnp.abs(fwd(x, k).astype(jnp.float32) - ref.astype(jnp.float32))))
            jax.block_until_ready(dw(x, k))
            tf = timeit(lambda: jax.block_until_ready(fwd(x, k)), 10) * 1e3
            tw = timeit(lambda: jax.block_until_ready(dw(x, k)), 10) * 1e3
            emit(kind="trunk_op", dtype=dtype, batch=b, op=f"conv1_1 as {tag}", fwd_ms=round(tf, 3),
                 fwd_plus_dw_ms=round(tw, 3), max_abs_diff_to_direct=err)
        # The kernel's forms and launch shapes, each timed back to back (pipelined: dispatch hidden, so the
        # numbers are the GPU's) next to cuDNN's direct convolution timed the same way.
        from jaxdet.ops import conv as conv_mod
        zb = jnp.zeros((k.shape[-1],), k.dtype)
        direct = jax.jit(conv)
        jax.block_until_ready(direct(x, k))
        t_direct = pipelined(lambda: direct(x, k), jax.block_until_ready, 30) * 1e3
        emit(kind="conv1_sweep", dtype=dtype, batch=b, variant="cudnn", ms=round(t_direct, 3))
        for variant in () if wgrad_only else ("rank1", "dot"):
            for tile in (64, 128, 256):
                for warps in (2, 4, 8):
                    if left() < 12:
                        return
                    fn = jax.jit(lambda x, k, _v=variant, _t=tile, _w=warps: conv_mod._conv_pallas(
                        x, k, zb, False, variant=_v, tile=_t, warps=_w))
                    try:
                        err = float(jnp.max(jnp.abs(fn(x, k).astype(jnp.float32) - ref.astype(jnp.float32))))
                        t = pipelined(lambda: fn(x, k), jax.block_until_ready, 30) * 1e3
                    except Exception as e:  # noqa: BLE001 - a launch shape Triton rejects is a result too
                        emit(kind="conv1_sweep", variant=variant, tile=tile, warps=warps, error=repr(e)[:300])
                        continue
                    emit(kind="conv1_sweep", dtype=dtype, batch=b, variant=variant, tile=tile, warps=warps,
                         ms=round(t, 3), vs_cudnn=round(t_direct / t, 2), max_abs_diff_to_direct=err)
        # conv1_1's kernel + bias gradients (the train step's, ReLU mask included): XLA's mask pass and cuDNN's
        # transposed convolution (conv3x3_relu backward="xla") against the Pallas weight-gradient kernel
        # ("kernel") at each launch shape, pipelined
        y = jax.jit(lambda x, k: conv3x3_relu(x, k, zb))(x, k)
        gy = jnp.asarray(rng.normal(size=y.shape), dt)
        wx = jax.jit(lambda x, y, g: conv_mod._wgrad_xla(x, y, g, True))
        want = wx(x, y, gy)
        t_x = pipelined(lambda: wx(x, y, gy), jax.block_until_ready, 30) * 1e3
        emit(kind="conv1_wgrad_sweep", dtype=dtype, batch=b, variant="xla", ms=round(t_x, 3))
        for tile in (64, 128, 256):
            for warps in (2, 4, 8):
                if left() < 12:
                    return
                fn = jax.jit(lambda x, y, g, _t=tile, _w=warps: conv_mod._wgrad_pallas(x, y, g, True, tile=_t,
                                                                                        warps=_w))
                try:
                    got = fn(x, y, gy)
                    err = max(float(jnp.max(jnp.abs(a.astype(jnp.float32) - w.astype(jnp.float32))))
                              for a, w in zip(got, want))
                    t = pipelined(lambda: fn(x, y, gy), jax.block_until_ready, 30) * 1e3
                except Exception as e:  # noqa: BLE001 - a launch shape Triton rejects is a result too
                    emit(kind="conv1_wgrad_sweep", tile=tile, warps=warps, error=repr(e)[:300])
                    continue
                emit(kind="conv1_wgrad_sweep", dtype=dtype, batch=b, variant="kernel", tile=tile, warps=warps,
                     ms=round(t, 3), vs_xla=round(t_x / t, 2), max_abs_diff_to_xla=err)
        if not wgrad_only:
            pools(dt, b, hw)

    def pools(dt, b, hw):
        # The pools' forward + backward: XLA's select_and_scatter ("lax"), jaxdet's mask by its two backward
        # forms (jaxdet.ops.max_pool_2x2's backward="reduce" / "slices"), and ReLU + pool as the trunk runs them
        # (conv output -> ReLU -> pool, differentiated back to the conv output) with the ReLU's gradient from its
        # input (jax.nn.relu) or from its output (jaxdet.ops.relu), and as one op (jaxdet.ops.relu_max_pool_2x2);
        # each timed pipelined (the GPU's time).
        pool = jaxdet.ops.max_pool_2x2
        for st, ch in ((1, 64), (2, 128), (3, 256), (4, 512)):
            h, w = hw[st - 1]
            x = jnp.asarray(rng.normal(size=(b, h, w, ch)), dt)
            lax_pool = lambda v: nnx.max_pool(v, window_shape=(2, 2), strides=(2, 2), padding="VALID")  # noqa: E731
            rec = {}
            for tag, f in (("lax", lax_pool), ("mask_reduce", lambda v: pool(v, backward="reduce")),
                           ("mask_slices", lambda v: pool(v, backward="slices")),
                           ("nn_relu+reduce", lambda v: pool(jax.nn.relu(v), backward="reduce")),
                           ("ops_relu+slices", lambda v: pool(jaxdet.ops.relu(v), backward="slices")),
                           ("relu_max_pool", jaxdet.ops.relu_max_pool_2x2)):
                if left() < 8:
                    return
                fn = jax.jit(lambda v, f=f: jax.vjp(f, v)[1](jnp.ones_like(f(v)))[0])
                jax.block_until_ready(fn(x))
                rec[tag] = round(pipelined(lambda: fn(x), jax.block_until_ready, 20) * 1e3, 3)
            emit(kind="trunk_op", dtype=jnp.dtype(dt).name, batch=b, op=f"pool{st} @{h}x{w}x{ch} fwd+bwd pipelined ms",
                 **rec)

    def train_stages(dtype, b, only=None, pool="mask"):
        """Where the train step's time goes: the step's loss cut into parts, each jitted alone (value_and_grad
        w.r.t. the params unless "fwd"), with XLA's temp-memory estimate of each. Parts:
          trunk+rpn          the RPN loss alone (trunk, fusion, RPN, anchor targets): forward + backward
          +head@fixed_rois   plus the box head on fixed RoIs (RoI targets sampled from fixed proposals)
          full grad          the whole loss as the step computes it (proposals from the RPN, NMS 12000 -> 2000)
          full step          the step itself (full grad + optimizer update + metrics)
          propose alone      the proposal stage forward only (top-k 12000, decode, NMS 0.7, top-2000)
          fwd loss           the whole loss, forward only
        The differences name the costs: proposals in training = full grad - (+head@fixed_rois), optimizer =
        full step - full grad."""
        import dataclasses

        import optax

        from jaxdet import losses, targets
        from jaxdet import train as jtrain
        from jaxdet import train_config as tcm
        from jaxdet.data.loader import normalize_on_device

        cfg = base.replace(dtype=dtype, impl=pool_impl[pool])
        tc = dataclasses.replace(tcm.default_config(preset), model=cfg, batch_size=b)
        tcfg = tc.targets
        model = nnx.merge(nnx.split(nnx.eval_shape(lambda: make(cfg)))[0], jax.tree.map(jnp.copy, state))
        model.train()
        gd, params, rng_state, other = nnx.split(model, nnx.Param, nnx.RngState, ...)
        boxes, labels, mask = synthetic_gt(b)
        batch = {"images": jnp.asarray(rng.integers(0, 255, size=(b, HP, WP, 3)).astype(np.uint8)),
                 "image_hw": jnp.asarray(np.tile([[H, W]], (b, 1)).astype(np.float32)),
                 "gt_boxes": jnp.asarray(boxes), "gt_labels": jnp.asarray(labels), "gt_mask": jnp.asarray(mask)}
        key = jax.random.key(0)

        def loss(params, batch, fixed_props=None, parts=("rpn", "head")):
            k_drop, k_rpn, k_roi = jax.random.split(key, 3)
            m = nnx.merge(gd, params, jtrain._reseed(rng_state, k_drop), other)
            fmap = m.features(normalize_on_device(batch["images"], batch["image_hw"]))
            obj, deltas = m.rpn(fmap)
            anchors = m.anchors(fmap.shape[1:3])
            at = targets.batched_anchor_targets(k_rpn, anchors, batch["gt_boxes"], batch["gt_mask"],
                                                batch["image_hw"], tcfg)
            terms = losses.rpn_loss(obj, deltas, at.labels, at.box_targets, num_locations=fmap.shape[1] * fmap.shape[2],
                                    n_cls=tcfg.rpn_batch, lam=tc.rpn_lambda, beta=tc.smooth_l1_beta)
            if "head" in parts:
                if fixed_props is None:
                    props, pvalid = m.propose(obj, deltas, anchors, batch["image_hw"], training=True)
                else:
                    props, pvalid = fixed_props
                rt = targets.batched_roi_targets(k_roi, props, pvalid, batch["gt_boxes"], batch["gt_labels"],
                                                 batch["gt_mask"], tcfg)
                lg, dd = m.head(fmap, rt.rois)
                terms = {**terms, **losses.head_loss(lg, dd, rt.labels, rt.box_targets, rt.valid,
                                                     beta=tc.smooth_l1_beta, lam=tc.head_lambda)}
            return sum(terms.values())

        def props_of(params, batch):
            m = nnx.merge(gd, params, jtrain._reseed(rng_state, key), other)
            fmap = m.features(normalize_on_device(batch["images"], batch["image_hw"]))
            obj, deltas = m.rpn(fmap)
            return fmap, obj, deltas, m.anchors(fmap.shape[1:3])

        _, obj0, dl0, anc0 = jax.jit(props_of)(params, batch)

        def propose_alone(obj, dl, hw, gd=gd):
            m = nnx.merge(gd, params, jtrain._reseed(rng_state, key), other)
            return m.propose(obj, dl, anc0, hw, training=True)

        fixed = jax.jit(propose_alone)(obj0, dl0, batch["image_hw"])
        tx = tcm.make_optimizer(tc, 1000)[0]
        opt_state = tx.init(params)
        step_fn = jtrain.make_train_step(gd, rng_state, tc, tx, 0)
        g = lambda f: jax.value_and_grad(f)  # noqa: E731
        parts = [
            ("trunk+rpn", lambda: (jax.jit(g(lambda p: loss(p, batch, parts=("rpn",)))), (params,))),
            ("+head@fixed_rois", lambda: (jax.jit(g(lambda p, fx: loss(p, batch, fx))), (params, fixed))),
            ("full grad", lambda: (jax.jit(g(lambda p: loss(p, batch))), (params,))),
            ("full step", lambda: (jax.jit(step_fn), (params, other, opt_state, batch, jnp.int32(0),
                                                       jnp.float32(1e-3)))),
            ("propose alone", lambda: (jax.jit(propose_alone), (obj0, dl0, batch["image_hw"]))),
            ("fwd loss", lambda: (jax.jit(lambda p: loss(p, batch)), (params,))),
        ]
        for name, build_fn in parts:
            if only is not None and name not in only:
                continue
            if left() < 25:
                emit(kind="skipped", what=f"train stage {name}", reason="budget")
                return
            fn, args = build_fn()
            t0 = time.time()
            compiled = fn.lower(*args).compile()
            ct = time.time() - t0
            try:
                mem = compiled.memory_analysis()
                temp_gib = round(mem.temp_size_in_bytes / 2 ** 30, 2)
            except Exception:
                temp_gib = None
            jax.block_until_ready(compiled(*args))
            t = timeit(lambda: jax.block_until_ready(compiled(*args)), 3 if TINY else 8)
            emit(kind="train_stage", impl="jaxdet", dtype=dtype, batch=b, part=name, ms=round(t * 1e3, 3),
                 compile_s=round(ct, 1), temp_gib=temp_gib, pool=pool)
        if only is not None and "propose alone" not in only:
            return
        # the proposals' NMS (12000 boxes per image under vmap) with each exact method (ModelConfig.impl's
        # rpn_nms_method and nms_block); "none" = top-k, decode and clip without any NMS (the first 2000 boxes
        # kept): what the NMS costs on top
        from jaxdet.models.rpn import RPN_BOX_WEIGHTS

        def propose_no_nms(obj, dl, hw):
            pre, post = min(cfg.rpn_pre_nms_top_n_train, obj.shape[1]), cfg.rpn_post_nms_top_n_train

            def one(o, d, hw1):
                _, idx = jax.lax.top_k(o, pre)
                boxes = jaxdet.ops.clip_boxes(jaxdet.ops.decode_boxes(d[idx], anc0[idx], RPN_BOX_WEIGHTS), hw1)
                return boxes[jnp.arange(post)], jnp.ones((post,), bool)  # (a gather clamps past pre)

            return jax.vmap(one)(obj, dl, hw)

        variants = [("fixpoint", None), ("fixpoint_unrolled", None), ("rank", None), ("none", None)] + [
            ("blocked", blk) for blk in (512, 1024, 2048, 4096)]
        for meth, blk in variants:
            if left() < 15:
                break
            tag = meth if blk is None else f"{meth}{blk}"
            if meth == "none":
                f = propose_no_nms
            else:
                impl_v = {"rpn_nms_method": meth, **({"nms_block": blk} if blk else {})}
                gd_v = nnx.graphdef(nnx.eval_shape(lambda: make(cfg.replace(impl=impl_v))))
                f = functools.partial(propose_alone, gd=gd_v)
            fn = jax.jit(f).lower(obj0, dl0, batch["image_hw"]).compile()
            out = fn(obj0, dl0, batch["image_hw"])
            same = bool(np.array_equal(np.asarray(out[1]), np.asarray(fixed[1])))
            t = timeit(lambda: jax.block_until_ready(fn(obj0, dl0, batch["image_hw"])), 3 if TINY else 10)
            same_boxes = bool(np.array_equal(np.asarray(out[0]), np.asarray(fixed[0])))
            emit(kind="train_stage", impl="jaxdet", dtype=dtype, batch=b, part=f"propose alone nms={tag}",
                 ms=round(t * 1e3, 3), same_valid_as_default=same, same_boxes_as_default=same_boxes,
                 kept=int(np.asarray(out[1]).sum()))

    need_inf, need_train = (5, 5) if TINY else (14, 60)
    b0, t0 = INFER_BATCHES[0], TRAIN_BATCHES[0]
    if PLAN == "train-stages":  # where the batch-8 train step's time goes (bf16, then fp32)
        if "proposals" in ARGS:   # the proposal stage alone, with each NMS method
            guarded(f"jax proposals bf16 b{t0}", lambda: train_stages("bfloat16", t0, ("propose alone",)), 30)
        if "trunk-ops" in ARGS:
            guarded(f"jax trunk ops bf16 b{t0}", lambda: trunk_ops("bfloat16", t0), 30)
        if "nms-ab" in ARGS:   # the train step with the RPN's NMS set to each method (impl.rpn_nms_method)
            for meth in ("fixpoint_unrolled", "blocked"):
                guarded(f"jax train bf16 b{t0} nms={meth}", lambda: train(
                    "bfloat16", t0, f"nms={meth}", impl={"rpn_nms_method": meth}), need_train)
        if "only" in ARGS:
            return
        if "pool-ab" in ARGS:   # the same parts with the old pool, then the new one, in this run
            only = ("trunk+rpn", "full step")
            for kind in ("lax", "mask"):   # inference: only the pool's forward differs
                guarded(f"jax infer bf16 b{b0} pool={kind}", lambda: infer(
                    "bfloat16", b0, f"pool={kind}", impl=pool_impl[kind]), need_inf)
            for kind in ("lax", "mask"):
                guarded(f"jax train stages bf16 b{t0} pool={kind}", lambda: train_stages(
                    "bfloat16", t0, only, pool=kind), 60)
            guarded(f"jax train stages float32 b{t0}", lambda: train_stages("float32", t0, ("full step",)), 60)
            return
        for dt in DTYPES:
            guarded(f"jax train stages {dt} b{t0}", lambda: train_stages(dt, t0), 60)
        return
    if PLAN == "infer-relu-pool":  # inference with the trunk's ReLU + pool fused and separate, twice, interleaved
        rp = "relu_pool=separate"
        for rnd in (1, 2):
            guarded(f"jax infer bf16 b{b0} round {rnd}", lambda: infer("bfloat16", b0, f"round={rnd}"), need_inf)
            guarded(f"jax infer bf16 b{b0} {rp} round {rnd}", lambda: infer(
                "bfloat16", b0, f"{rp} round={rnd}", impl={"relu_pool": "separate"}), need_inf)
        emit(kind="marker", what="stages, relu_pool=fused")
        guarded("jax stages bf16", lambda: stages("bfloat16", b0), need_inf)
        emit(kind="marker", what=f"stages, {rp}")
        guarded(f"jax stages bf16 {rp}", lambda: stages("bfloat16", b0, impl={"relu_pool": "separate"}), need_inf)
        return
    if PLAN == "stages":  # inference's cumulative stage cut alone (bf16, batch 8)
        guarded("jax stages bf16", lambda: stages("bfloat16", b0), need_inf)
        return
    if PLAN == "train":  # training steps only (batch 8 then 2, both precisions): a device call of their own
        for b in TRAIN_BATCHES:
            for dt in DTYPES:
                guarded(f"jax train {dt} b{b}", lambda: train(dt, b), need_train)
        return
    if PLAN == "train-drift":  # bf16 batch-8 step times over 60 steps for each RPN NMS sweep setting
        # --sweeps=FAST:REMAINDER,... (ModelConfig.impl.nms_fast_sweeps, nms_remainder_sweeps); default: the
        # config's (a third field "frozen": conv1-2 frozen, frozen_stages=2)
        sets = [p.split(":") for p in ARGS["sweeps"].split(",")] if "sweeps" in ARGS else [
            [str(base.impl.nms_fast_sweeps), str(base.impl.nms_remainder_sweeps)]]
        for fs, rs, *fr in sets:
            over = dict(frozen_stages=2) if fr == ["frozen"] else {}
            tag = f"nms_sweeps={fs}:{rs}" + (" frozen_stages=2" if over else "")
            over["impl"] = {"nms_fast_sweeps": int(fs), "nms_remainder_sweeps": int(rs)}
            guarded(f"jax train drift {tag}", lambda: train_drift("bfloat16", t0, tag, 5 if TINY else 60, **over),
                    need_train)
        return
    if PLAN == "train-cb-off":  # the bf16 train rows in a process whose XLA_FLAGS turn command buffers (CUDA
        # graphs) off (the driver adds the flag; session 21: they made no difference)
        cb = "command_buffers=off"
        if "--xla_gpu_enable_command_buffer=" not in os.environ.get("XLA_FLAGS", ""):
            raise SystemExit("--plan=train-cb-off wants XLA_FLAGS=--xla_gpu_enable_command_buffer= "
                             "(the driver sets it)")
        guarded(f"jax train bf16 b{t0} {cb}", lambda: train("bfloat16", t0, cb), need_train)
        guarded(f"jax train bf16 b{t0} frozen_stages=2 {cb}", lambda: train(
            "bfloat16", t0, f"frozen_stages=2 {cb}", frozen_stages=2), need_train)
        return
    if PLAN == "final":  # second device call: same-run ratios at batch 8, where the time goes, variants
        # The defaults (inference; the train step with every layer trained and with conv1-2 frozen, the
        # fine-tuning recipe, in both frameworks), bf16; inference with conv1_1 by XLA's convolution (cuDNN)
        # instead of jaxdet.ops.conv3x3_relu's Pallas kernel ("conv_impl=xla")
        ci = "conv_impl=xla"
        guarded(f"jax infer bfloat16 b{b0}", lambda: infer("bfloat16", b0), need_inf)
        guarded(f"jax infer bf16 b{b0} {ci}", lambda: infer("bfloat16", b0, ci, impl={"conv1": "xla"}), need_inf)
        guarded(f"jax train bfloat16 b{t0}", lambda: train("bfloat16", t0), need_train)
        guarded(f"jax train bf16 b{t0} frozen_stages=2", lambda: train(
            "bfloat16", t0, "frozen_stages=2", frozen_stages=2), need_train)
        # the step index made per call on the host, as every train row before session 22 did
        guarded(f"jax train bf16 b{t0} train_args=host", lambda: with_global(
            "TRAIN_ARGS", "host", lambda: train("bfloat16", t0, "train_args=host")), need_train)
        # each stage's last ReLU and its pool as two ops (ModelConfig.impl.relu_pool = "separate") instead of
        # jaxdet.ops.relu_max_pool_2x2
        rp, sep = "relu_pool=separate", {"relu_pool": "separate"}
        guarded(f"jax train bf16 b{t0} {rp}", lambda: train("bfloat16", t0, rp, impl=sep), need_train)
        guarded(f"jax train bf16 b{t0} frozen_stages=2 {rp}", lambda: train(
            "bfloat16", t0, f"frozen_stages=2 {rp}", frozen_stages=2, impl=sep), need_train)
        # conv1_1's kernel and bias gradients by XLA's mask pass and cuDNN's transposed convolution
        # (ModelConfig.impl.conv1_bwd = "xla") instead of jaxdet's Pallas weight-gradient kernel; conv1 is
        # frozen in the frozen rows
        wk = "conv1_1_bwd=xla"
        guarded(f"jax train bf16 b{t0} {wk}", lambda: train("bfloat16", t0, wk, impl={"conv1_bwd": "xla"}),
                need_train)
        guarded("jax stages bf16", lambda: stages("bfloat16", b0), need_inf)
        guarded(f"jax infer float32 b{b0}", lambda: infer("float32", b0), need_inf)
        guarded(f"jax train float32 b{t0}", lambda: train("float32", t0), need_train)
        for tag, over in (("rpn_post_nms_top_n_test=300", dict(rpn_post_nms_top_n_test=300)),
                          ("roi_op=align", dict(roi_op="align")), ("nms=hard", dict(nms="hard"))):
            guarded(f"jax infer bf16 b{b0} {tag}", lambda: infer("bfloat16", b0, tag, **over), need_inf)
        return
    # full plan, priority order: the batch-8 numbers first; each guarded by the remaining budget
    for dt in DTYPES:
        guarded(f"jax infer {dt} b{b0}", lambda: infer(dt, b0), need_inf)
    for dt in DTYPES:
        guarded(f"jax train {dt} b{t0}", lambda: train(dt, t0), need_train)
    for b in INFER_BATCHES[1:]:
        for dt in DTYPES:
            guarded(f"jax infer {dt} b{b}", lambda: infer(dt, b), need_inf)
    for b in TRAIN_BATCHES[1:]:
        for dt in DTYPES:
            guarded(f"jax train {dt} b{b}", lambda: train(dt, b), need_train)
    guarded("jax stages bf16", lambda: stages("bfloat16", b0), need_inf)


def fallback_step(graphdef, rng_state, cfg):
    """SGD-momentum step from jaxdet.targets + jaxdet.losses (used only if jaxdet.train is unavailable)."""
    import jax
    import jax.numpy as jnp
    import optax
    from flax import nnx

    from jaxdet import losses, targets

    tcfg = targets.default_config()
    tx = optax.chain(optax.add_decayed_weights(1e-4), optax.trace(decay=0.9))
    base = jax.random.key(0)

    def step_fn(params, other, opt_state, batch, step, lr):
        k_rpn, k_roi = jax.random.split(jax.random.fold_in(base, step))

        def loss_fn(params, other):
            model = nnx.merge(graphdef, params, rng_state, other)
            fmap = model.features(batch["images"])
            obj, dl = model.rpn(fmap)
            hf, wf = fmap.shape[1:3]
            anchors = model.anchors((hf, wf))
            at = targets.batched_anchor_targets(k_rpn, anchors, batch["gt_boxes"], batch["gt_mask"],
                                                batch["image_hw"], tcfg)
            rpn = losses.rpn_loss(obj, dl, at.labels, at.box_targets, num_locations=hf * wf)
            props, pv = model.propose(obj, dl, anchors, batch["image_hw"], training=True)
            rt = targets.batched_roi_targets(k_roi, props, pv, batch["gt_boxes"], batch["gt_labels"],
                                             batch["gt_mask"], tcfg)
            lg, bd = model.head(fmap, rt.rois)
            head = losses.head_loss(lg, bd, rt.labels, rt.box_targets, rt.valid)
            return sum({**rpn, **head}.values())

        loss, grads = jax.value_and_grad(loss_fn)(params, other)
        d, opt_state = tx.update(grads, opt_state, params)
        params = jax.tree.map(lambda p, u: p - lr * u, params, d)
        return params, other, opt_state, {"loss": loss}

    return step_fn, tx


# ------------------------------------------------------------------------------------------ torchvision
def run_torch():
    try:
        import torch
        import torchvision
    except ImportError as e:
        emit(kind="skipped", what="torchvision", reason=str(e))
        return
    if not torch.cuda.is_available() and not TINY:
        emit(kind="skipped", what="torchvision", reason="no CUDA")
        return
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    torch.backends.cudnn.benchmark = True
    emit(kind="env", part="torch", torch=torch.__version__, torchvision=torchvision.__version__,
         card=torch.cuda.get_device_name(0) if dev.type == "cuda" else "cpu")

    model = torch_reference.vgg16_faster_rcnn(K, H, W, dev)
    opt = torch.optim.SGD(model.parameters(), lr=1e-3, momentum=0.9, weight_decay=1e-4)
    g = torch.Generator().manual_seed(0)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    def infer(dtype, b, tag="default"):
        model.eval()
        imgs = [torch.rand(3, H, W, generator=g).to(dev) for _ in range(b)]

        def launch():
            with torch.no_grad(), torch.autocast(dev.type, dtype=torch.bfloat16, enabled=dtype == "bfloat16"):
                return model(imgs)

        def run():
            out = launch()
            sync()
            return out

        run()
        run()
        reps = 2 if TINY else (20 if b >= 8 else 30)
        t = timeit(run, reps)
        tp = pipelined(launch, lambda _: sync(), reps)
        dets = float(np.mean([len(o["scores"]) for o in run()]))
        emit(kind="result", impl="torchvision", mode="inference", dtype=dtype, batch=b, variant=tag,
             img_per_s=round(b / t, 2), ms_per_batch=round(t * 1e3, 3), img_per_s_pipelined=round(b / tp, 2),
             mean_dets=dets)

    def train(dtype, b, tag="default", frozen_stages=0):
        """``frozen_stages=2``: conv1-2 not trained (``requires_grad=False``, jaxdet's ``frozen_stages=2``)."""
        model.train()
        frozen = [p for p in model.backbone.body[:10].parameters()] if frozen_stages == 2 else []
        assert frozen_stages in (0, 2) and (not frozen_stages or len(frozen) == 8)
        for p in frozen:
            p.requires_grad_(False)
        boxes, labels, mask = synthetic_gt(b)
        imgs = [torch.rand(3, H, W, generator=g).to(dev) for _ in range(b)]
        tg = [{"boxes": torch.from_numpy(boxes[i][mask[i]]).to(dev),
               "labels": torch.from_numpy(labels[i][mask[i]].astype(np.int64) + 1).to(dev)} for i in range(b)]
        loss_box = []

        def launch():
            opt.zero_grad(set_to_none=True)
            with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=dtype == "bfloat16"):
                ld = model(imgs, tg)
            loss = sum(ld.values())
            loss.backward()
            opt.step()
            return loss

        def step():
            loss = launch()
            sync()
            loss_box[:] = [float(loss)]

        try:
            step()
            step()
            reps = 2 if TINY else (8 if b >= 8 else 10)
            # the state now, so the loop stretch below runs the same steps (the samplers' draws too: seeded)
            snap = (copy.deepcopy(model.state_dict()), copy.deepcopy(opt.state_dict()))
            torch.manual_seed(0)
            ts = train_stretch(step)
            t = float(np.mean(ts))
            model.load_state_dict(snap[0])
            opt.load_state_dict(snap[1])
            torch.manual_seed(0)
            tl = train_loop_stretch(launch, lambda loss: loss_box.__setitem__(slice(None), [float(loss)]))
            tp = pipelined(launch, lambda _: sync(), reps)
        finally:
            for p in frozen:
                p.requires_grad_(True)
        emit(kind="result", impl="torchvision", mode="train", dtype=dtype, batch=b, variant=tag,
             img_per_s=round(b / t, 2), ms_per_step=round(t * 1e3, 2), ms_max=round(max(ts) * 1e3, 2),
             img_per_s_first8=round(b / float(np.median(ts[:8])), 2), img_per_s_loop=round(b / tl, 2),
             ms_per_step_loop=round(tl * 1e3, 2), img_per_s_pipelined=round(b / tp, 2),
             loss=loss_box[0])

    def infer_post(dtype, b, post):
        model.rpn._post_nms_top_n["testing"] = post
        try:
            infer(dtype, b, tag=f"rpn_post_nms_top_n_test={post}")
        finally:
            model.rpn._post_nms_top_n["testing"] = 1000

    b0, t0 = INFER_BATCHES[0], TRAIN_BATCHES[0]
    if PLAN == "train-drift":  # the references of the drift rows: bf16 batch 8, every layer and conv1-2 frozen
        guarded(f"torch train bfloat16 b{t0}", lambda: train("bfloat16", t0), 10)
        guarded(f"torch train bfloat16 b{t0} frozen_stages=2",
                lambda: train("bfloat16", t0, "frozen_stages=2", frozen_stages=2), 10)
        return
    if PLAN in ("train", "train-stages"):
        for b in (TRAIN_BATCHES if PLAN == "train" else TRAIN_BATCHES[:1]):
            for dt in DTYPES:
                guarded(f"torch train {dt} b{b}", lambda: train(dt, b), 10)
        return
    for dt in DTYPES:
        guarded(f"torch infer {dt} b{b0}", lambda: infer(dt, b0), 8)
    for dt in DTYPES:
        guarded(f"torch train {dt} b{t0}", lambda: train(dt, t0), 10)
    if PLAN == "final":
        guarded(f"torch train bfloat16 b{t0} frozen_stages=2",
                lambda: train("bfloat16", t0, "frozen_stages=2", frozen_stages=2), 10)
    for dt in DTYPES:
        guarded(f"torch infer {dt} b{b0} post300", lambda: infer_post(dt, b0, 300), 8)
    for b in INFER_BATCHES[1:]:
        for dt in DTYPES:
            guarded(f"torch infer {dt} b{b}", lambda: infer(dt, b), 8)
    for b in TRAIN_BATCHES[1:]:
        for dt in DTYPES:
            guarded(f"torch train {dt} b{b}", lambda: train(dt, b), 10)


# -------------------------------------------------------------------------------------------- driver
def summarize(lines):
    res = [json.loads(x) for x in lines if x.startswith("{") and '"kind": "result"' in x]
    by = {(r["impl"], r["mode"], r["dtype"], r["batch"], r.get("variant", "default")): r for r in res}
    for (impl, mode, dt, b, v), r in sorted(by.items()):
        if impl != "jaxdet":
            continue
        ref = by.get(("torchvision", mode, dt, b, v))
        jaxdet_only = ("roi_pool=", "weights_", "soft_nms=", "conv_impl=", "relu_grad=", "pool_bwd=",
                       "command_buffers=", "relu_pool=", "conv1_1_bwd=", "train_args=")
        if ref is None and v.startswith(jaxdet_only):
            ref = by.get(("torchvision", mode, dt, b, "default"))
        for only in (" conv_impl=", " relu_grad=", " command_buffers=", " relu_pool=", " conv1_1_bwd=",
                     " train_args="):  # jaxdet-only variants
            if ref is None and only in v:
                ref = by.get(("torchvision", mode, dt, b, v.split(only)[0]))
        if ref:
            extra = {}
            if r.get("img_per_s_loop") and ref.get("img_per_s_loop"):
                extra.update(jaxdet_loop=r["img_per_s_loop"], torchvision_loop=ref["img_per_s_loop"],
                             speedup_loop=round(r["img_per_s_loop"] / ref["img_per_s_loop"], 2))
            if r.get("img_per_s_pipelined") and ref.get("img_per_s_pipelined"):
                extra.update(jaxdet_pipelined=r["img_per_s_pipelined"],
                             torchvision_pipelined=ref["img_per_s_pipelined"],
                             speedup_pipelined=round(r["img_per_s_pipelined"] / ref["img_per_s_pipelined"], 2))
            emit(kind="ratio", mode=mode, dtype=dt, batch=b, variant=v, jaxdet=r["img_per_s"],
                 torchvision=ref["img_per_s"], speedup=round(r["img_per_s"] / ref["img_per_s"], 2), **extra)


def main():
    if PART == "jax":
        return run_jax()
    if PART == "torch":
        return run_torch()
    lines = []
    # torchvision first (no compiles: fast), then jaxdet; separate processes so neither holds the other's
    # GPU memory and each framework's allocator starts clean.
    # (--plan=train-cb-off, the bf16 train rows in a process without XLA's command buffers, runs alone now:
    # session 21 found command buffers no part of the train step's time)
    parts = [("torch", 0.4, PLAN), ("jax", 1.0, PLAN)]
    for part, share, plan in parts:
        budget = max(10.0, left() * share) if part == "torch" else left()
        env = dict(os.environ)
        if plan == "train-cb-off":
            env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_gpu_enable_command_buffer=").strip()
        cmd = [sys.executable, os.path.abspath(__file__), f"--part={part}", f"--budget-s={budget:.0f}",
               f"--t0={time.time():.3f}", f"--plan={plan}"] + (["--tiny"] if TINY else []) + [
               f"--{k}={ARGS[k]}" for k in ("trunk-ops", "pool-ab", "only", "proposals", "nms-ab", "conv-impl",
                                     "train-args", "conv-kernel", "sweeps")
               if k in ARGS]
        try:
            p = subprocess.run(cmd, capture_output=True, text=True, timeout=max(budget + 120, 60), env=env)
            out, err = p.stdout, p.stderr
        except subprocess.TimeoutExpired as e:
            out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
            err = "timeout"
        sys.stdout.write(out)
        sys.stdout.flush()
        if err.strip():
            tail = "\n".join(err.strip().splitlines()[-8:])
            print(json.dumps({"kind": "stderr", "part": part, "tail": tail[-1500:]}), flush=True)
        lines += out.splitlines()
    summarize(lines)


if __name__ == "__main__":
    main()
