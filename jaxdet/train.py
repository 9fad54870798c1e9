"""Training loop: one jitted, data-parallel train step, resumable orbax checkpoints, progress and logs.

``train(cfg, train_ds, workdir)`` trains a jaxdet Faster R-CNN with the seed's recipe (jaxdet.train_config):

* Step: backbone -> RPN -> anchor targets -> RPN loss (eq. (2)); proposals (gradients stopped) -> RoI
  sampling -> head -> head loss; SGD update. Approximate joint training, as Faster R-CNN's end-to-end mode.
  Static shapes throughout: one compile per shape bucket.
* Devices: a ``jax.sharding.Mesh`` over every device (of every process) with one axis ``"batch"``; batches
  are sharded on it, parameters and optimizer state replicated. The same code runs on one CPU, one GPU or
  several devices (``batch_size``, the global batch, must be a multiple of the device count).
* Several processes (hosts): after ``jax.distributed.initialize`` (``python -m jaxdet train --coordinator
  ...``) every process runs this same loop on the global mesh: its loader decodes only the rows of each global
  batch that its devices hold (``jax.make_array_from_process_local_data`` assembles the global batch), the
  train step is one SPMD program, and orbax writes each checkpoint once (all processes call save; the primary
  process writes the replicated arrays). Process 0 alone writes the logs, the exported model and the
  evaluation; the others print nothing.
* Randomness: the step's PRNG key is ``fold_in(key(seed), step)`` (anchor/RoI sampling, dropout), data order
  and flips are a function of ``(seed, epoch)``, so a resumed run repeats an uninterrupted one exactly.
* Checkpoints: ``WORKDIR/checkpoints`` (orbax ``CheckpointManager``; each step is written to a temporary
  directory and renamed, so it is atomic) every ``checkpoint_every`` steps and at the end, keeping the last
  ``keep_checkpoints``, each with a SHA-256 digest of every array (:mod:`jaxdet.train_checkpoints`). Rerunning
  on the same workdir verifies the newest checkpoint (orbax metadata, digests, finite values), prints
  ``resuming from step N`` and continues with the same data order and optimizer state; a damaged one is
  reported by name, moved to ``WORKDIR/checkpoints.damaged/`` and the run resumes from the newest intact one.
* Interrupts: SIGINT (Ctrl-C) and SIGTERM are polled between steps: the step in flight finishes, its state is
  checkpointed under its own step number, and :class:`jaxdet.runguard.TrainingInterrupted` is raised (the CLI
  exits 130 / 143); a second signal stops at once without a new checkpoint. Either way the same command resumes
  to bitwise the weights of an uninterrupted run. One run per workdir: ``WORKDIR/run.lock``
  (:class:`jaxdet.runguard.WorkdirLock`).
* Monitoring: a tqdm bar (loss terms, img/s, ETA), ``WORKDIR/train_log.jsonl`` (one JSON object per
  ``log_every`` steps with losses, lr, img/s and the input pipeline's share of step time). A NaN/inf loss or
  gradient stops training with :class:`TrainingDiverged` naming the step; no checkpoint is written after it,
  so the last good one stays.
* Export: at the end the model goes to ``WORKDIR/model`` through :func:`jaxdet.checkpoint.save_model`; with a
  validation set it is evaluated (``WORKDIR/eval.json`` + markdown + per-class AP chart).
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import time
import warnings
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from jaxdet import losses, targets
from jaxdet.config import ModelConfig
from jaxdet.data.coco import DetectionDataset
from jaxdet.data.loader import TrainLoader, normalize_on_device
from jaxdet.train_checkpoints import TrainCheckpoints
from jaxdet.train_config import TrainConfig, config_to_dict, make_optimizer, resolve_frozen_stages

__all__ = ["TrainingDiverged", "train", "make_train_step", "make_mesh", "init_from_model"]

_RUN_ONLY = {"steps", "epochs", "checkpoint_every", "keep_checkpoints", "log_every", "progress",
             "max_steps_this_run", "loader_threads", "prefetch", "imagenet_weights",
             "init_weights"}
_BATCH_KEYS = ("images", "image_hw", "gt_boxes", "gt_labels", "gt_mask")


def init_from_model(model, path, class_names) -> int:
    """Copies the weights of the model exported at ``path`` (``jaxdet.checkpoint.save_model``) into ``model``
    in place: the start of a fine-tuning run. Returns the number of arrays copied.

    Raises ValueError when the class names differ (a detector of other classes needs a new head, not this) or
    when any weight's shape differs from ``model``'s (naming the first ones), FileNotFoundError when ``path``
    holds no exported model.
    """
    from jaxdet.checkpoint import _WEIGHTS, load_model

    src, meta = load_model(path)
    if list(meta["class_names"]) != list(class_names):
        raise ValueError(f"init_weights {path}: its classes {list(meta['class_names'])} differ from the training "
                         f"set's {list(class_names)}")
    dst_state, src_state = nnx.state(model, _WEIGHTS), nnx.state(src, _WEIGHTS)
    dst, new = nnx.to_pure_dict(dst_state), nnx.to_pure_dict(src_state)
    flat_d = dict(jax.tree_util.tree_flatten_with_path(dst)[0])
    flat_s = dict(jax.tree_util.tree_flatten_with_path(new)[0])
    bad = [jax.tree_util.keystr(k) for k in flat_d if k not in flat_s or flat_s[k].shape != flat_d[k].shape]
    bad += [jax.tree_util.keystr(k) for k in flat_s if k not in flat_d]
    if bad:
        raise ValueError(f"init_weights {path}: its weights do not match this model's architecture "
                         f"({len(bad)} differ, e.g. {bad[:3]}); use the same model settings as the exported one")
    nnx.replace_by_pure_dict(dst_state, jax.tree.map(lambda d, s: jnp.asarray(s, d.dtype), dst, new))
    nnx.update(model, dst_state)
    return len(flat_d)


class TrainingDiverged(RuntimeError):
    """A non-finite loss or gradient; ``step`` (1-based) is the step that produced it, ``last_checkpoint`` the
    step of the newest checkpoint left on disk (None if none)."""

    def __init__(self, msg, step, last_checkpoint):
        super().__init__(msg)
        self.step = step
        self.last_checkpoint = last_checkpoint


def make_mesh(devices=None) -> Mesh:
    """A 1-D mesh with axis ``"batch"`` over ``devices`` (default: ``jax.devices()``, every device of every
    process; the local devices when there is one process)."""
    devs = list(devices) if devices is not None else jax.devices()
    return Mesh(np.array(devs), ("batch",))


def _process_block(mesh: Mesh, batch_size: int) -> None:
    """Checks that this process's devices are the ``process_index``-th equal, contiguous block of the mesh, so
    that the loader's rows ``[p * B / P, (p + 1) * B / P)`` are the rows they hold (``jax.devices()`` is
    ordered by process). Raises ValueError otherwise."""
    nproc, me = jax.process_count(), jax.process_index()
    flat = list(mesh.devices.flat)
    mine = [i for i, d in enumerate(flat) if d.process_index == me]
    per = len(flat) // nproc
    if len(flat) % nproc or mine != list(range(me * per, (me + 1) * per)):
        raise ValueError(f"process {me} of {nproc}: its devices must be block {me} of {nproc} equal, contiguous "
                         f"blocks of the mesh (mesh positions {mine} of {len(flat)}); use the default devices")


def _reseed(rng_state, key):
    """Replace every RNG key in an nnx RngState tree by ``fold_in(key, i)`` and every count by 0."""
    leaves, treedef = jax.tree.flatten(rng_state)
    out = []
    for i, leaf in enumerate(leaves):
        if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            out.append(jax.random.fold_in(key, i))
        else:
            out.append(jnp.zeros_like(leaf))
    return jax.tree.unflatten(treedef, out)


def make_train_step(graphdef, rng_state, cfg: TrainConfig, tx, seed: int) -> Callable:
    """The pure train step ``(params, other, opt_state, batch, step, lr) -> (params, other, opt_state, metrics)``.

    ``params`` / ``other`` are the nnx.Param and remaining (e.g. BatchNorm statistics) states of the model
    split as ``nnx.split(model, nnx.Param, nnx.RngState, ...)``; ``batch`` the arrays of
    :class:`jaxdet.data.loader.TrainLoader` (uint8 images, normalized here; image_hw, gt_boxes, gt_labels,
    gt_mask); ``step`` an
    int32 scalar (0-based index of the update), ``lr`` the float32 learning rate of this step (the schedule is
    evaluated on the host, so one compiled step serves every schedule). ``tx`` is the direction
    transformation of :func:`jaxdet.train_config.make_optimizer`. Metrics: float32 scalars ``loss`` (total), ``rpn_cls``,
    ``rpn_reg``, ``head_cls``, ``head_reg``, ``grad_norm``, ``lr``, ``rpn_pos`` and ``roi_fg`` (mean sampled
    positives per image).
    """
    tcfg = cfg.targets
    base_key = jax.random.key(seed)

    def step_fn(params, other, opt_state, batch, step, lr):
        key = jax.random.fold_in(base_key, step)
        k_drop, k_rpn, k_roi = jax.random.split(key, 3)

        def loss_fn(params, other):
            # nnx Variables may only be mutated (BatchNorm statistics) at the trace level that created them:
            # rebuild the state's Variables here, inside the grad trace.
            params, other = jax.tree.map(lambda x: x, (params, other))
            model = nnx.merge(graphdef, params, _reseed(rng_state, k_drop), other)
            images = normalize_on_device(batch["images"], batch["image_hw"])
            fmap = model.features(images)
            obj, deltas = model.rpn(fmap)
            hf, wf = fmap.shape[1], fmap.shape[2]
            anchors = model.anchors((hf, wf))
            at = targets.batched_anchor_targets(k_rpn, anchors, batch["gt_boxes"], batch["gt_mask"],
                                                batch["image_hw"], tcfg)
            rpn = losses.rpn_loss(obj, deltas, at.labels, at.box_targets, num_locations=hf * wf,
                                  n_cls=tcfg.rpn_batch, lam=cfg.rpn_lambda, beta=cfg.smooth_l1_beta)
            props, pvalid = model.propose(obj, deltas, anchors, batch["image_hw"], training=True)
            rt = targets.batched_roi_targets(k_roi, props, pvalid, batch["gt_boxes"], batch["gt_labels"],
                                             batch["gt_mask"], tcfg)
            cls_logits, box_deltas = model.head(fmap, rt.rois)
            head = losses.head_loss(cls_logits, box_deltas, rt.labels, rt.box_targets, rt.valid,
                                    beta=cfg.smooth_l1_beta, lam=cfg.head_lambda)
            terms = {**rpn, **head}
            total = sum(terms.values())
            new_other = nnx.split(model, nnx.Param, nnx.RngState, ...)[3]
            stats = {"rpn_pos": jnp.mean(jnp.sum(at.labels == 1, axis=1).astype(jnp.float32)),
                     "roi_fg": jnp.mean(jnp.sum(rt.labels > 0, axis=1).astype(jnp.float32))}
            return total, (terms, stats, new_other)

        (total, (terms, stats, new_other)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, other)
        import optax

        direction, opt_state = tx.update(grads, opt_state, params)
        params = jax.tree.map(lambda p, d: p - (lr * d).astype(p.dtype), params, direction)
        metrics = {"loss": total, **terms, **stats, "grad_norm": optax.tree.norm(grads), "lr": lr}
        return params, new_other, opt_state, jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), metrics)

    return step_fn


_STEP_CACHE: dict = {}
_INIT_CACHE: dict = {}
_INIT_FN_CACHE: dict = {}


def _step_key(cfg: TrainConfig, num_classes, mesh):
    c = config_to_dict(cfg)
    keep = {k: c[k] for k in ("rpn_lambda", "head_lambda", "smooth_l1_beta", "momentum", "weight_decay",
                              "grad_clip_norm", "seed", "prng_impl", "model", "targets")}
    return json.dumps(keep, sort_keys=True), int(num_classes), tuple(str(d) for d in mesh.devices.flat)


def init_model(mcfg, num_classes: int, seed: int):
    """Build a FasterRCNN with its parameters initialised by one jitted call (instead of one compile per
    initializer shape, which costs minutes on a small CPU). The seed is an argument of that call, so it compiles
    once per (config, K, PRNG impl); the parameters are cached per seed in-process. On a CPU the call compiles
    at XLA optimization level 1 (it runs once: 4 s instead of 16 s for the tiny preset, with bitwise the same
    parameters as the default level there).
    Returns a fresh model each call."""
    from jaxdet.models.faster_rcnn import build

    impl = str(jax.random.key_impl(jax.random.key(0)))
    fkey = (json.dumps(mcfg.to_dict(), sort_keys=True), int(num_classes), impl)
    key = fkey + (int(seed),)
    if fkey not in _INIT_FN_CACHE:
        make = lambda k: build(mcfg, num_classes, rngs=nnx.Rngs(k))  # noqa: E731
        graphdef, _ = nnx.split(nnx.eval_shape(make, jax.random.key(0)))
        lowered = jax.jit(lambda k: nnx.split(make(k))[1]).lower(jax.random.key(0))
        opts = {"xla_backend_optimization_level": 1} if jax.default_backend() == "cpu" else None
        _INIT_FN_CACHE[fkey] = (graphdef, lowered.compile(compiler_options=opts))
    graphdef, fn = _INIT_FN_CACHE[fkey]
    if key not in _INIT_CACHE:
        _INIT_CACHE[key] = fn(jax.random.key(int(seed)))
    state = _INIT_CACHE[key]
    # Fresh buffers: the train step donates its inputs, the cache must survive that.
    return nnx.merge(graphdef, jax.tree.map(jnp.copy, state))


# -- the loop ----------------------------------------------------------------------------------------

def _fmt_metrics(m):
    return {k: float(v) for k, v in m.items()}


def _saved_frozen_stages(workdir) -> int | None:
    """model.frozen_stages of the run that started in ``workdir`` (its train_config.json), or None."""
    try:
        with open(os.path.join(workdir, "train_config.json")) as f:
            v = json.load(f).get("model", {}).get("frozen_stages")
    except (OSError, ValueError):
        return None
    return int(v) if isinstance(v, int) else None


def _check_resume_config(workdir, cfg, log):
    path = os.path.join(workdir, "train_config.json")
    now = config_to_dict(cfg)
    if os.path.isfile(path):
        with open(path) as f:
            old = json.load(f)
        try:  # a run started before a ModelConfig field existed: compare with that field's default
            old["model"] = ModelConfig.from_dict(old["model"]).to_dict()
        except (KeyError, TypeError, ValueError):
            pass
        diff = sorted(k for k in set(old) | set(now) if k not in _RUN_ONLY and old.get(k) != now.get(k))
        if diff:
            warnings.warn(f"{workdir}: config differs from the run that started here in {diff}; the resumed "
                          f"run will not repeat it exactly", stacklevel=3)
    with open(path + ".tmp", "w") as f:
        json.dump(now, f, indent=1)
    os.replace(path + ".tmp", path)


def check_training_set(ds: DetectionDataset) -> None:
    """Raises ValueError for a training set a detector cannot learn from: no images, or no boxes at all (every
    image background: the RPN and the head would see no positive for the whole schedule)."""
    if len(ds) == 0:
        raise ValueError(f"the training set {ds.source or ''} has no images".replace("  ", " "))
    n_boxes = sum(len(r.boxes) for r in ds.records)
    if n_boxes == 0:
        crowd = sum(len(r.crowd_boxes) for r in ds.records)
        raise ValueError(f"the training set {ds.source or ''} has {len(ds)} images but no boxes to train on"
                         + (f" (only {crowd} crowd / difficult regions, which are never targets)" if crowd else "")
                         + "; check its annotations")


def train(cfg: TrainConfig, train_ds: DetectionDataset, workdir: str, *, val_ds: DetectionDataset | None = None,
          val_gt=None, log: Callable[[str], None] = print, devices=None) -> dict[str, Any]:
    """Train (or resume training) a detector; see the module docstring and :func:`_train`.

    Around the run: the training set is checked (:func:`check_training_set`); ``WORKDIR/run.lock`` is held
    (:class:`jaxdet.runguard.WorkdirLock`: another live run on the workdir raises
    :class:`jaxdet.runguard.WorkdirInUse`, a dead one's lock is taken over with a warning); SIGINT / SIGTERM
    (single-process runs, main thread) finish the step in flight, checkpoint exactly its state and raise
    :class:`jaxdet.runguard.TrainingInterrupted` (``checkpoint``: that step), so the same call resumes as if
    never stopped. A signal before the first step or during the export stops at once, writing nothing new.
    """
    from jaxdet.runguard import StopSignals, WorkdirLock

    check_training_set(train_ds)
    os.makedirs(workdir, exist_ok=True)
    ctx = jax.default_prng_impl(cfg.prng_impl) if cfg.prng_impl else contextlib.nullcontext()
    lock = WorkdirLock(workdir) if jax.process_index() == 0 else contextlib.nullcontext()
    stop = StopSignals(log) if jax.process_count() == 1 else None
    with ctx, lock, (stop or contextlib.nullcontext()):
        return _train(cfg, train_ds, workdir, val_ds=val_ds, val_gt=val_gt, log=log, devices=devices, stop=stop)


def _train(cfg: TrainConfig, train_ds: DetectionDataset, workdir: str, *, val_ds: DetectionDataset | None = None,
           val_gt=None, log: Callable[[str], None] = print, devices=None, stop=None) -> dict[str, Any]:
    """Train (or resume training) a detector; see the module docstring.

    Args:
      cfg: TrainConfig (model, targets and recipe).
      train_ds: training set (its class names become the model's).
      workdir: run directory (created); holds checkpoints/, train_log.jsonl, train_config.json, model/.
      val_ds, val_gt: optional validation set (and COCO ground truth, e.g. its json path) evaluated at the end.
      log: where messages go (``resuming from step N``, summaries).
      devices: devices of the mesh (default: ``jax.devices()``, all devices of all processes).
      stop: the :class:`jaxdet.runguard.StopSignals` of the run (None: signals are not handled).

    Returns:
      dict: ``start_step``, ``step`` (steps done when the run ended), ``total_steps``, ``last`` (metrics of
      the last step), ``img_per_s`` and ``data_share`` (steady state: steps that compiled are left out),
      ``compile_s``, ``model_dir`` (the export), ``eval`` (report or None), ``model`` (the trained
      FasterRCNN, in train mode).

    Raises:
      TrainingDiverged: non-finite loss or gradient (the message names the step and the checkpoint kept).
      ValueError: batch size not a multiple of the device count, an empty dataset, a checkpoint from a
        different configuration.
    """
    import optax  # noqa: F401  (imported here so `import jaxdet` stays light)

    mesh, lead, log = _mesh_for(cfg, devices, log)
    repl, data_sh = NamedSharding(mesh, P()), NamedSharding(mesh, P("batch"))
    os.makedirs(workdir, exist_ok=True)
    ckpt = TrainCheckpoints(os.path.join(workdir, "checkpoints"), cfg.keep_checkpoints)
    start = ckpt.latest_step() or 0  # provisional: the restore below falls back past damaged checkpoints
    cfg, why = resolve_frozen_stages(cfg, _saved_frozen_stages(workdir) if start else None)
    log(why)
    if lead:
        _check_resume_config(workdir, cfg, log)
    mcfg = cfg.model
    loader = TrainLoader(train_ds, batch_size=cfg.batch_size, min_size=mcfg.min_size, max_size=mcfg.max_size,
                         buckets=mcfg.shape_buckets, max_gt=cfg.max_gt, flip=cfg.flip, seed=cfg.seed,
                         threads=cfg.loader_threads, prefetch=cfg.prefetch, process_index=jax.process_index(),
                         process_count=jax.process_count())
    tx, schedule, total = make_optimizer(cfg, loader.steps_per_epoch)
    model, graphdef, rng_state, state, start = _initial_state(cfg, train_ds, tx, ckpt, repl, log)
    if start:
        log(f"resuming from step {start} (of {total}) in {workdir}")
    jstep = _compiled_step(cfg, graphdef, rng_state, tx, train_ds.num_classes, mesh, repl, data_sh)

    end = total if not cfg.max_steps_this_run else min(total, start + cfg.max_steps_this_run)
    progress = _Progress(cfg, start, end, total, loader.steps_per_epoch, os.path.join(workdir, "train_log.jsonl"),
                         lead, ckpt, workdir)
    stop = stop if stop is not None else _NoSignals()

    def save(step, state):
        ckpt.save(step, state, {"total_steps": total, "steps_per_epoch": loader.steps_per_epoch,
                                "class_names": list(train_ds.class_names)})

    state, step = _run_steps(jstep, state, (loader, schedule), (start, end), cfg, data_sh, progress, save, ckpt,
                             stop)
    ckpt.close()

    params, other, _ = state
    if jax.process_count() > 1:
        # The replicated global arrays span other processes' devices: keep this process's own copy, so the
        # export and the evaluation below run on local devices only.
        params, other = jax.tree.map(lambda x: x.addressable_data(0), (params, other))
    nnx.update(model, params, other)
    timing = progress.timing
    steady = timing["steady_s"]
    result = {"start_step": start, "step": step, "total_steps": total, "last": progress.last_metrics,
              "img_per_s": timing["steady_steps"] * cfg.batch_size / steady if steady else None,
              "data_share": timing["steady_wait"] / steady if steady else None,
              "compile_s": timing["compile_s"], "devices": [str(d) for d in mesh.devices.flat],
              "model_dir": os.path.join(workdir, "model"), "eval": None, "model": model}
    if lead:
        _export_and_evaluate(result, cfg, train_ds, workdir, val_ds, val_gt, log)
    return result


def _mesh_for(cfg: TrainConfig, devices, log):
    """(mesh over ``devices``, whether this is process 0, the log function: silent on the other processes).
    Raises ValueError when the batch does not divide over the devices."""
    devices = list(devices) if devices is not None else jax.devices()
    ndev = len(devices)
    if cfg.batch_size % ndev:
        raise ValueError(f"batch_size={cfg.batch_size} is not a multiple of the {ndev} devices of the mesh; "
                         f"use --set batch_size={ndev * max(1, cfg.batch_size // ndev)} or fewer devices")
    mesh = make_mesh(devices)
    lead = jax.process_index() == 0
    if jax.process_count() > 1:
        _process_block(mesh, cfg.batch_size)
        if not lead:
            log = lambda m: None  # noqa: E731  (process 0 reports for everyone)
    return mesh, lead, log


def _initial_state(cfg: TrainConfig, train_ds: DetectionDataset, tx, ckpt, repl, log):
    """The model (train mode; ImageNet / init weights loaded at step 0) and the train state ``(params, other,
    opt_state)`` on the mesh: restored from the newest intact checkpoint when there is one (damaged ones are
    reported and set aside: :meth:`jaxdet.train_checkpoints.TrainCheckpoints.restore_newest`). Returns (model,
    graphdef, rng_state, state, start step)."""
    model = init_model(cfg.model, train_ds.num_classes, cfg.seed)
    model.train()
    start = 0
    if ckpt.latest_step():
        graphdef, params, rng_state, other = nnx.split(model, nnx.Param, nnx.RngState, ...)
        state, _, start = ckpt.restore_newest((params, other, tx.init(params)), repl, log)
        if start:
            return model, graphdef, rng_state, state, start
        log(f"no intact checkpoint left in {ckpt.directory}: starting from step 0")
    if cfg.imagenet_weights:
        from jaxdet.weights import load_imagenet_vgg16

        info = load_imagenet_vgg16(model, cfg.imagenet_weights)
        log(f"loaded ImageNet weights from {cfg.imagenet_weights}: {len(info['loaded'])} layers, "
            f"head {info.get('head', [])}")
    if cfg.init_weights:
        n = init_from_model(model, cfg.init_weights, train_ds.class_names)
        log(f"initialized {n} weight arrays from the model in {cfg.init_weights}")
    graphdef, params, rng_state, other = nnx.split(model, nnx.Param, nnx.RngState, ...)
    state = jax.device_put((params, other, tx.init(params)), repl)
    return model, graphdef, rng_state, state, 0


def _compiled_step(cfg: TrainConfig, graphdef, rng_state, tx, num_classes: int, mesh, repl, data_sh):
    """The jitted train step for this configuration and mesh, built once per process (:func:`_step_key`)."""
    skey = _step_key(cfg, num_classes, mesh)
    if skey not in _STEP_CACHE:
        step_fn = make_train_step(graphdef, rng_state, cfg, tx, cfg.seed)
        _STEP_CACHE[skey] = jax.jit(step_fn, in_shardings=(repl, repl, repl, data_sh, repl, repl),
                                    out_shardings=(repl, repl, repl, repl), donate_argnums=(0, 1, 2))
    return _STEP_CACHE[skey]


class _Progress:
    """The loop's bookkeeping of each finished step: the divergence check, compile / steady-state timing, the
    JSON-lines log every ``log_every`` steps and the progress bar. ``handle((step, metrics on device,
    compiled?, wait seconds))`` is called one step late, so the host reads step i - 1's metrics while step i
    runs."""

    def __init__(self, cfg: TrainConfig, start: int, end: int, total: int, steps_per_epoch: int, log_path: str,
                 lead: bool, ckpt, workdir: str):
        from tqdm import tqdm

        self.cfg, self.end, self.steps_per_epoch = cfg, end, steps_per_epoch
        self.log_path, self.lead, self.ckpt, self.workdir = log_path, lead, ckpt, workdir
        self.bar = tqdm(total=total, initial=start, desc="train", unit="step",
                        disable=not (cfg.progress and lead), dynamic_ncols=True)
        self.timing = {"steady_s": 0.0, "steady_steps": 0, "steady_wait": 0.0, "compile_s": 0.0}
        self.window = {"t": time.perf_counter(), "steps": 0, "wait": 0.0, "busy": 0.0, "busy_steps": 0}
        self.last_metrics: dict[str, float] = {}
        self.t_prev = time.perf_counter()
        self.start = start

    def _check_finite(self, s: int, m: dict) -> None:
        """Raises TrainingDiverged for a non-finite loss or gradient norm of step ``s`` (0-based). At the first
        step after a resume the message names the checkpoint: its state passed its checks but diverges at once,
        which the learning rate of an uninterrupted run's next step does not explain."""
        if math.isfinite(m["loss"]) and math.isfinite(m["grad_norm"]):
            return
        self.ckpt.wait()
        keep = self.ckpt.latest_step()
        bad = "loss" if not math.isfinite(m["loss"]) else "gradient norm"
        value = m["loss"] if bad == "loss" else m["grad_norm"]
        if self.start and s == self.start:
            where = self.ckpt.path(self.start)
            raise TrainingDiverged(
                f"non-finite {bad} ({value}) at step {s + 1}, the first step after resuming from checkpoint "
                f"{where}: that checkpoint's state diverges at once, so suspect the checkpoint (altered or written "
                f"by another configuration), not the learning rate; move {where} away to resume from the one "
                f"before it, or start a new --workdir", s + 1, keep)
        raise TrainingDiverged(
            f"non-finite {bad} ({m['loss'] if bad == 'loss' else m['grad_norm']}) at step {s + 1}; training "
            f"stopped. The last good checkpoint is "
            f"{'step ' + str(keep) if keep else 'none (no checkpoint was written yet)'} in {self.workdir}/checkpoints; "
            f"lower lr (--set lr=...), add warm-up (--set warmup_steps=...) or clip gradients "
            f"(--set grad_clip_norm=10) and rerun to resume from it.", s + 1, keep)

    def handle(self, p) -> None:
        s, m, compiled, wait = p
        m = _fmt_metrics(jax.device_get(m))
        now = time.perf_counter()
        dt, self.t_prev = now - self.t_prev, now
        self._check_finite(s, m)
        timing, window = self.timing, self.window
        if compiled:
            timing["compile_s"] += dt
        else:
            timing["steady_s"] += dt
            timing["steady_steps"] += 1
            timing["steady_wait"] += wait
        self.last_metrics = m
        window["steps"] += 1
        window["wait"] += wait
        if not compiled:
            window["busy"] += dt
            window["busy_steps"] += 1
        self.bar.update(1)
        if window["steps"] and ((s + 1) % self.cfg.log_every == 0 or s + 1 == self.end):
            self._log_window(s, m, now)

    def _log_window(self, s: int, m: dict, now: float) -> None:
        """One train_log.jsonl record for the steps since the last one; the rate counts steady steps only
        (steps that compiled a new shape bucket would swamp it)."""
        window = self.window
        busy = window["busy"]
        rec = {"step": s + 1, "epoch": (s + 1) / self.steps_per_epoch, "time": time.time(), **m,
               "img_per_s": window["busy_steps"] * self.cfg.batch_size / busy if busy > 0 else None,
               "data_share": window["wait"] / max(now - window["t"], 1e-9),
               "compiled_steps": window["steps"] - window["busy_steps"]}
        if self.lead:
            with open(self.log_path, "a") as f:
                f.write(json.dumps(rec) + "\n")
        self.bar.set_postfix({k: f"{m[k]:.3f}" for k in ("loss", "rpn_cls", "rpn_reg", "head_cls", "head_reg")}
                             | {"img/s": f"{rec['img_per_s'] or 0:.1f}"}, refresh=False)
        window.update(t=now, steps=0, wait=0.0, busy=0.0, busy_steps=0)

    def close(self) -> None:
        self.bar.close()


def _global_batch(batch: dict, data_sh) -> dict:
    """The loader's batch as arrays sharded over the mesh's batch axis (with several processes, each one's
    rows go to its own devices)."""
    arrays = {k: batch[k] for k in _BATCH_KEYS}
    if jax.process_count() == 1:
        return jax.device_put(arrays, data_sh)
    return {k: jax.make_array_from_process_local_data(data_sh, v) for k, v in arrays.items()}


class _NoSignals:
    """StopSignals' interface for a run that handles no signals (several processes, or not the main thread)."""

    requested = None
    deferred = critical = staticmethod(contextlib.nullcontext)


def _run_steps(jstep, state, data, span, cfg: TrainConfig, data_sh, progress: _Progress, save, ckpt, stop):
    """Steps ``span = (start, end)``, ``start .. end - 1``, of ``data = (loader, lr schedule)``: each launched
    before the previous one's metrics are read; a checkpoint every ``checkpoint_every`` steps and at the end.

    A stop signal (``stop.requested``, polled between steps, where ``state`` is exactly the state after
    ``step`` steps) ends the loop: the last launched step finishes, its metrics are checked, and its state is
    checkpointed as ``step`` (unless that checkpoint exists); then :class:`TrainingInterrupted` names it.
    Returns (state, steps done)."""
    from jaxdet.runguard import TrainingInterrupted

    loader, schedule = data
    start, end = span
    step, saved, pending = start, start, None  # pending: (step index, metrics on device, compiled?, wait s)
    seen_shapes: set = set()
    it = loader.iterate(start_step=start, num_steps=end - start)
    try:
        with stop.deferred():
            w0 = loader.wait_seconds
            for batch in it:
                if stop.requested:
                    break
                wait = loader.wait_seconds - w0  # time the loop blocked for this batch
                shape = batch["images"].shape
                compiled = shape not in seen_shapes
                seen_shapes.add(shape)
                p, o, s_opt, metrics = jstep(*state, _global_batch(batch, data_sh), jnp.int32(step),
                                             jnp.float32(schedule(step)))
                state = (p, o, s_opt)
                if pending is not None:
                    progress.handle(pending)
                pending = (step, metrics, compiled, wait)
                step += 1
                if step % cfg.checkpoint_every == 0 or step == end:
                    progress.handle(pending)
                    pending = None
                    with stop.critical():
                        save(step, state)
                    saved = step
                w0 = loader.wait_seconds
            if pending is not None:
                progress.handle(pending)
                pending = None
            if stop.requested and saved != step:
                with stop.critical():
                    save(step, state)
                    ckpt.wait()
                saved = step
    except TrainingInterrupted as e:  # a second signal: stopped at once, the step in flight discarded
        raise TrainingInterrupted(f"{e}; the newest checkpoint is step {saved or 'none'}", e.signum,
                                  saved or None) from None
    finally:
        it.close()
        progress.close()
        with stop.critical():
            ckpt.wait()
    if stop.requested:
        import signal

        name = signal.Signals(stop.requested).name
        if not saved:
            raise TrainingInterrupted(f"{name}: stopped before the first step; nothing was written",
                                      stop.requested, None)
        raise TrainingInterrupted(f"{name}: stopped after step {step}; checkpoint {ckpt.path(saved)} holds its "
                                  f"state; rerun the same command to resume", stop.requested, saved)
    return state, step


def _export_and_evaluate(result: dict, cfg: TrainConfig, train_ds: DetectionDataset, workdir: str, val_ds, val_gt,
                         log) -> None:
    """Process 0's end of a run: export the model to ``result["model_dir"]``, log a summary and, when the run
    reached its last step and has a validation set, evaluate it (``result["eval"]``)."""
    from jaxdet.checkpoint import save_model

    model, model_dir, step, total = result["model"], result["model_dir"], result["step"], result["total_steps"]
    save_model(model_dir, model, train_ds.class_names,
               extra={"step": step, "total_steps": total, "train_config": config_to_dict(cfg)})
    if step == result["start_step"]:
        log(f"nothing to train: the checkpoint is at step {step} of {total}; model exported to {model_dir}")
    else:
        log(f"step {step}/{total}: loss {result['last'].get('loss', float('nan')):.4f}; "
            f"{result['img_per_s'] or 0:.1f} img/s, input pipeline {100 * (result['data_share'] or 0):.1f}% of "
            f"step time; model exported to {model_dir}")
    if val_ds is not None and step == total:
        result["eval"] = evaluate_model(model, train_ds.class_names, val_ds, gt=val_gt,
                                        out_json=os.path.join(workdir, "eval.json"))
        log(f"validation AP {result['eval']['coco']['AP']:.4f}, AP50 {result['eval']['coco']['AP50']:.4f}")


def evaluate_model(model, class_names, ds: DetectionDataset, *, gt=None, out_json: str | None = None,
                   batch_size: int = 2, voc: bool = False) -> dict:
    """Evaluate an in-memory model on ``ds`` through :class:`jaxdet.Detector` (its default proposal count);
    writes the report files when ``out_json`` is given. Returns the report dict."""
    from jaxdet.detector import Detector
    from jaxdet.evaluate import evaluate_detector, write_report

    model.eval()
    det = Detector(model, class_names, batch_size=batch_size)
    report = evaluate_detector(lambda imgs, n: det.detect(list(imgs)), ds, voc=voc, gt=gt, batch_size=8)
    model.train()
    if out_json:
        write_report(report, out_json)
    return report
