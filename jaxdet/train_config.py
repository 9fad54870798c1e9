"""Training configuration: the seed's recipe as :func:`default_config`, and ``--set key=value`` overrides.

The recipe (Xiao et al. 2020, "training" paragraph; Ren et al. 2015): SGD with momentum 0.9, weight decay
1e-4, 2 images per batch, 11 epochs at learning rate 1e-3 divided by 10 at epochs 7 and 10, dropout 0.5 in
the head (a model field), 256 anchors and 128 RoIs per image (target fields). Warm-up is optional (off).

A :class:`TrainConfig` holds the detector's :class:`jaxdet.config.ModelConfig` (``model``) and the target
assignment's :class:`jaxdet.targets.TargetConfig` (``targets``). :func:`apply_overrides` resolves each
``key=value`` by field name across the three and the model's implementation section
(:class:`jaxdet.config.ImplConfig`, ``model.impl``): ``lr``, ``width``, ``rpn_batch``, ``relu_pool`` ...; a
dotted name (``model.width``, ``impl.relu_pool`` or ``model.impl.relu_pool``) selects one explicitly. Values are parsed by the field's current type: bools accept
true/false/1/0, tuples accept JSON (``[[96,128],[128,96]]``) or comma lists (``7,10``), ``frozen_stages``
an integer or ``auto`` (None: decided by :func:`resolve_frozen_stages`).

Schedules are given in epochs. When ``steps`` is set (> 0) training runs that many steps and the epoch
milestones scale to it (milestone e -> round(e / epochs * steps)); otherwise
``steps = ceil(epochs * steps_per_epoch)``.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field, fields
from typing import Any

from jaxdet.config import ImplConfig, ModelConfig, get_preset
from jaxdet.targets import TargetConfig

__all__ = ["TrainConfig", "default_config", "apply_overrides", "apply_eval_overrides", "EVAL_FIELDS",
           "schedule_steps", "make_optimizer", "frozen_param",
           "resolve_frozen_stages",
           "config_to_dict", "config_from_dict"]


@dataclass
class TrainConfig:
    """Everything a training run needs besides the data paths.

    Optimisation
      batch_size: images per step over all devices (a multiple of the local device count).
      epochs: length in epochs (float allowed); steps: total steps (0 = from epochs).
      lr, lr_decay_epochs, lr_decay_factor: piecewise-constant schedule, milestones in epochs.
      momentum, weight_decay: SGD; decay applies to conv/linear kernels only (rank >= 2), not to biases
        or normalization scales (as Caffe's decay_mult 0 on biases). Parameters of the stages frozen by
        ``model.frozen_stages`` are not updated at all; left at None, the run freezes conv1-2 when it starts
        from ``imagenet_weights`` (the paper's fine-tuning recipe) and nothing otherwise, see
        :func:`resolve_frozen_stages`.
      warmup_steps, warmup_factor: linear ramp from lr * warmup_factor over the first steps (0 = off).
      grad_clip_norm: global-norm clip (0 = off).
    Losses
      rpn_lambda: lambda of eq. (2) (10 with N_reg = the number of anchor locations); head_lambda: weight
      of the head's box term; smooth_l1_beta: eq. (5)'s transition (1).
    Data
      flip: random horizontal flips (p = 0.5); max_gt: ground-truth boxes kept per image (padded with a
      mask; more are dropped with a warning); seed: data order, flips, sampling, init; loader_threads,
      prefetch: background decoding threads and batches queued ahead.
    Run
      checkpoint_every: steps between orbax checkpoints (also one at the end); keep_checkpoints: how many
      to keep; log_every: steps between JSON-lines log records; progress: tqdm bar; imagenet_weights:
      optional torchvision VGG16 weights file for the backbone (jaxdet.weights); init_weights: optional
      model directory written by ``jaxdet train`` / ``jaxdet.checkpoint.save_model`` whose weights start the
      run (fine-tuning: same architecture and class names, fresh optimizer and schedule; read at step 0
      only, a resumed run keeps its checkpoint); max_steps_this_run: stop
      after this many steps in this process (0 = run to the end; for tests and time-boxed jobs);
      prng_impl: JAX PRNG implementation for init, sampling and dropout ("" = JAX's default threefry;
      "rbg" / "unsafe_rbg" compile several times faster on CPU and run faster on accelerators).
    Nested
      preset: the model preset name ``model`` started from; model: ModelConfig; targets: TargetConfig.
    """

    batch_size: int = 2
    epochs: float = 11.0
    steps: int = 0
    lr: float = 1e-3
    lr_decay_epochs: tuple[float, ...] = (7.0, 10.0)
    lr_decay_factor: float = 0.1
    momentum: float = 0.9
    weight_decay: float = 1e-4
    warmup_steps: int = 0
    warmup_factor: float = 1e-3
    grad_clip_norm: float = 0.0
    rpn_lambda: float = 10.0
    head_lambda: float = 1.0
    smooth_l1_beta: float = 1.0
    flip: bool = True
    max_gt: int = 100
    seed: int = 0
    loader_threads: int = 8
    prefetch: int = 4
    checkpoint_every: int = 1000
    keep_checkpoints: int = 3
    log_every: int = 20
    progress: bool = True
    imagenet_weights: str = ""
    init_weights: str = ""
    max_steps_this_run: int = 0
    prng_impl: str = ""
    preset: str = "vgg16_c4c5_2fc"
    model: ModelConfig = field(default_factory=lambda: get_preset("vgg16_c4c5_2fc"))
    targets: TargetConfig = field(default_factory=TargetConfig)

    def __post_init__(self):
        self.lr_decay_epochs = tuple(float(e) for e in self.lr_decay_epochs)
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        pos_int = ("batch_size", "max_gt", "checkpoint_every", "keep_checkpoints", "log_every", "loader_threads",
                   "prefetch")
        for n in pos_int:
            if int(getattr(self, n)) < 1:
                raise ValueError(f"TrainConfig.{n}={getattr(self, n)!r} must be >= 1")
        for n in ("steps", "warmup_steps", "max_steps_this_run"):
            if int(getattr(self, n)) < 0:
                raise ValueError(f"TrainConfig.{n}={getattr(self, n)!r} must be >= 0")
        if not self.epochs > 0:
            raise ValueError(f"TrainConfig.epochs={self.epochs!r} must be > 0")
        if not self.lr > 0:
            raise ValueError(f"TrainConfig.lr={self.lr!r} must be > 0")
        for n in ("weight_decay", "grad_clip_norm", "momentum"):
            if getattr(self, n) < 0:
                raise ValueError(f"TrainConfig.{n}={getattr(self, n)!r} must be >= 0")
        if not 0 < self.lr_decay_factor <= 1:
            raise ValueError(f"TrainConfig.lr_decay_factor={self.lr_decay_factor!r} must be in (0, 1]")
        if list(self.lr_decay_epochs) != sorted(self.lr_decay_epochs):
            raise ValueError(f"TrainConfig.lr_decay_epochs={self.lr_decay_epochs!r} must be increasing")
        if self.prng_impl not in ("", "threefry2x32", "rbg", "unsafe_rbg"):
            raise ValueError(f"TrainConfig.prng_impl={self.prng_impl!r}; expected '', 'threefry2x32', 'rbg' or "
                             f"'unsafe_rbg'")
        if not isinstance(self.model, ModelConfig):
            raise TypeError(f"TrainConfig.model must be a ModelConfig, got {type(self.model).__name__}")
        if not isinstance(self.targets, TargetConfig):
            raise TypeError(f"TrainConfig.targets must be a TargetConfig, got {type(self.targets).__name__}")


def default_config(preset: str = "vgg16_c4c5_2fc") -> TrainConfig:
    """The seed's training recipe for the given model preset (default: the paper's conv4_3+conv5_3 2fc)."""
    return TrainConfig(preset=preset, model=get_preset(preset))


def schedule_steps(cfg: TrainConfig, steps_per_epoch: int) -> tuple[int, tuple[int, ...]]:
    """(total steps, lr milestones in steps) for a dataset of ``steps_per_epoch`` batches.

    Raises ValueError if steps_per_epoch < 1.
    """
    if steps_per_epoch < 1:
        raise ValueError(f"steps_per_epoch must be >= 1, got {steps_per_epoch}")
    if cfg.steps > 0:
        total = int(cfg.steps)
        miles = tuple(int(round(e / cfg.epochs * total)) for e in cfg.lr_decay_epochs)
    else:
        total = int(math.ceil(cfg.epochs * steps_per_epoch))
        miles = tuple(int(round(e * steps_per_epoch)) for e in cfg.lr_decay_epochs)
    return total, tuple(m for m in miles if 0 < m < total)


def make_optimizer(cfg: TrainConfig, steps_per_epoch: int):
    """The recipe's optimizer: (direction transformation, learning-rate schedule, total steps).

    The transformation is optional global-norm clip -> weight decay on kernels (rank >= 2) -> momentum trace,
    i.e. ``optax.sgd`` without its final learning-rate scaling; the update is ``-schedule(step) * direction``.
    Keeping the schedule (an optax schedule: piecewise constant, optionally warmed up) outside lets one
    compiled train step serve any schedule or run length.
    """
    import jax
    import optax

    total, miles = schedule_steps(cfg, steps_per_epoch)
    sched = optax.piecewise_constant_schedule(cfg.lr, {m: cfg.lr_decay_factor for m in miles})
    if cfg.warmup_steps > 0:
        warm = optax.linear_schedule(cfg.lr * cfg.warmup_factor, cfg.lr, cfg.warmup_steps)
        base = sched
        # Milestones stay absolute (optax.join_schedules would shift the second schedule's step count).
        sched = lambda step: jax.numpy.where(step < cfg.warmup_steps, warm(step), base(step))  # noqa: E731
    parts = []
    if cfg.grad_clip_norm > 0:
        parts.append(optax.clip_by_global_norm(cfg.grad_clip_norm))
    if cfg.weight_decay > 0:
        parts.append(optax.add_decayed_weights(cfg.weight_decay, mask=lambda p: jax.tree.map(lambda x: x.ndim >= 2, p)))
    if cfg.momentum > 0:
        parts.append(optax.trace(decay=cfg.momentum, nesterov=False))
    tx = optax.chain(*parts)
    k = int(cfg.model.frozen_stages or 0)
    if k > 0:
        # Frozen stages get a zero direction: no weight decay, no momentum (their gradients are zero already,
        # the trunk stops them), so their parameters stay bitwise as loaded.
        labels = lambda params: jax.tree_util.tree_map_with_path(  # noqa: E731
            lambda path, _: "frozen" if frozen_param(path, k) else "train", params)
        tx = optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)
    return tx, sched, total


PRETRAINED_FROZEN_STAGES = 2


def resolve_frozen_stages(cfg: TrainConfig, saved: int | None = None) -> tuple[TrainConfig, str]:
    """The config with ``model.frozen_stages`` decided, and why (a sentence for the log).

    An explicit value (an int) stands. None becomes, in order: ``saved`` (the value the run being resumed
    started with, so a resume never changes which layers train), else :data:`PRETRAINED_FROZEN_STAGES` = 2
    when the run starts from ``imagenet_weights``: conv1_x and conv2_x keep their ImageNet values, as in
    tf-faster-rcnn's VGG16 (``trainable=False`` on conv1 and conv2; the seed says its code is based on the
    official TensorFlow Faster R-CNN), py-faster-rcnn (``lr_mult: 0``) and torchvision's detectors with a
    pretrained backbone; it also skips their backward pass, the most expensive layers per FLOP. With
    norm "batch" (vgg16_bn) that would leave BatchNorm statistics moving under frozen weights, so such a
    run trains every layer. Else (from scratch, or ``init_weights``) 0: every layer.
    """
    m = cfg.model
    if m.frozen_stages is not None:
        return cfg, f"frozen_stages={m.frozen_stages} (set in the config)"
    if saved is not None:
        k, why = int(saved), "as when this run started"
    elif cfg.imagenet_weights and m.norm != "batch":
        k, why = PRETRAINED_FROZEN_STAGES, "conv1-2 keep their ImageNet weights (the paper's recipe)"
    elif cfg.imagenet_weights:
        k, why = 0, "every layer trains: BatchNorm layers (norm 'batch') cannot be frozen here"
    else:
        k, why = 0, "every layer trains (no ImageNet weights)"
    return dataclasses.replace(cfg, model=dataclasses.replace(m, frozen_stages=k)), f"frozen_stages={k}: {why}"


def frozen_param(path, frozen_stages: int) -> bool:
    """Whether the parameter at a key path of the model's ``nnx.Param`` state belongs to a frozen VGG16
    stage (``backbone.layers.conv{s}_*`` with ``s <= frozen_stages``)."""
    keys = [getattr(k, "key", getattr(k, "name", None)) for k in path]
    return (len(keys) > 2 and keys[0] == "backbone" and keys[1] == "layers" and isinstance(keys[2], str)
            and keys[2].startswith("conv") and int(keys[2][4]) <= frozen_stages)


# -- overrides ---------------------------------------------------------------------------------------

def _parse(value: str, current: Any, name: str):
    v = value.strip()
    try:
        if current is None or (name.split(".")[-1] == "frozen_stages"):
            # the one optional field: an int, or auto/none for "let the training run decide"
            if v.lower() in ("auto", "none", "null"):
                return None
            current = 0
        if isinstance(current, bool):
            if v.lower() in ("1", "true", "yes", "on"):
                return True
            if v.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError("expected true/false")
        if isinstance(current, int):
            f = float(v)
            if f != int(f):
                raise ValueError("expected an integer")
            return int(f)
        if isinstance(current, float):
            return float(v)
        if isinstance(current, tuple):
            if v.startswith("["):
                parsed = json.loads(v)
            elif v == "":
                parsed = []
            else:
                parsed = [json.loads(p) if p.strip()[:1].isdigit() or p.strip()[:1] in "-." else p.strip()
                          for p in v.split(",")]
            return tuple(tuple(p) if isinstance(p, list) else p for p in parsed)
        return v
    except (ValueError, json.JSONDecodeError) as e:
        raise ValueError(f"--set {name}={value!r}: cannot parse as {type(current).__name__} ({e})") from None


def _owners(cfg: TrainConfig):
    top = {f.name for f in fields(TrainConfig)} - {"model", "targets"}
    return {"train": top, "model": {f.name for f in fields(ModelConfig)} - {"impl"},
            "targets": {f.name for f in fields(TargetConfig)}, "impl": {f.name for f in fields(ImplConfig)}}


def _scoped(k: str) -> str:
    """``model.impl.NAME`` is ``impl.NAME``."""
    return k[len("model."):] if k.startswith("model.impl.") else k


def _items(overrides: list[str] | dict[str, Any]) -> list[tuple[str, Any]]:
    """(key, value) pairs of ``KEY=VALUE`` strings or a dict. Raises ValueError for an item without ``=``."""
    if isinstance(overrides, dict):
        return [(k, v) for k, v in overrides.items()]
    items = []
    for s in overrides:
        if "=" not in s:
            raise ValueError(f"--set expects KEY=VALUE, got {s!r}")
        k, v = s.split("=", 1)
        items.append((k.strip(), v))
    return items


def apply_overrides(cfg: TrainConfig, overrides: list[str] | dict[str, Any]) -> TrainConfig:
    """A new TrainConfig with ``key=value`` overrides resolved by field name (see the module docstring).

    ``preset=NAME`` (applied first) restarts ``model`` from that preset. Raises ValueError for a malformed
    item, an unknown or ambiguous name, an unparsable value or a value the configs reject.
    """
    items = _items(overrides)
    owners = _owners(cfg)
    top, model_kw, target_kw, impl_kw = {}, {}, {}, {}
    for k, v in items:
        if k == "preset":
            cfg = dataclasses.replace(cfg, preset=str(v), model=get_preset(str(v)))
    for k, v in items:
        if k == "preset":
            continue
        if "." in k:
            scope, name = _scoped(k).split(".", 1)
            if scope not in owners or name not in owners[scope]:
                raise ValueError(f"unknown config field {k!r}; scopes: train, model, targets, impl")
            hits = [scope]
        else:
            name = k
            hits = [s for s, names in owners.items() if name in names]
        if not hits:
            known = sorted(set().union(*owners.values()))
            raise ValueError(f"unknown config field {k!r}; known fields: {known}")
        if len(hits) > 1:
            raise ValueError(f"config field {k!r} is ambiguous ({hits}); write e.g. {hits[0]}.{name}")
        scope = hits[0]
        holder = {"train": cfg, "model": cfg.model, "targets": cfg.targets, "impl": cfg.model.impl}[scope]
        current = getattr(holder, name)
        val = _parse(v, current, k) if isinstance(v, str) else v
        {"train": top, "model": model_kw, "targets": target_kw, "impl": impl_kw}[scope][name] = val
    if impl_kw:
        model_kw["impl"] = cfg.model.impl.replace(**impl_kw)
    model = cfg.model.replace(**model_kw) if model_kw else cfg.model
    targets = dataclasses.replace(cfg.targets, **target_kw) if target_kw else cfg.targets
    return dataclasses.replace(cfg, model=model, targets=targets, **top)


EVAL_FIELDS: tuple[str, ...] = (
    "nms", "soft_nms_method", "soft_nms_threshold", "soft_nms_sigma", "nms_threshold", "score_threshold",
    "pre_nms_detections", "max_detections", "rpn_pre_nms_top_n_test", "rpn_post_nms_top_n_test",
    "rpn_nms_threshold", "rpn_min_size", "dtype", "min_size", "max_size", "buckets",
)
"""ModelConfig fields ``jaxdet eval --set`` may change: they act at test time only and leave the parameters'
shapes as trained (post-processing, test-time proposals, compute dtype, preprocessing). Every
:class:`jaxdet.config.ImplConfig` field (``impl.NAME``) may be set too."""


def apply_eval_overrides(model: ModelConfig, overrides: list[str] | dict[str, Any]) -> tuple[ModelConfig, dict]:
    """A trained model's config with test-time ``key=value`` overrides (``jaxdet eval --set``).

    Keys are :data:`EVAL_FIELDS` names, bare or as ``model.NAME``, and ImplConfig fields, bare or as
    ``impl.NAME``; values are parsed as in :func:`apply_overrides`. Returns (the new ModelConfig, {name:
    parsed value} of the overrides applied; implementation fields as ``impl.NAME``).
    Raises ValueError for a malformed item, a training-only field (TrainConfig, TargetConfig, the
    ``*_train`` fields), a field that changes the model's architecture, an unknown name, an unparsable value
    or a value ModelConfig rejects, each naming the key.
    """
    train_only = {f.name for f in fields(TrainConfig)} - {"model", "targets"}
    train_only |= {f.name for f in fields(TargetConfig)}
    model_fields = {f.name for f in fields(ModelConfig)} - {"impl"}
    impl_fields = {f.name for f in fields(ImplConfig)}
    allowed = ", ".join(EVAL_FIELDS) + ", impl.*"
    applied: dict[str, Any] = {}
    impl_kw: dict[str, Any] = {}
    for k, v in _items(overrides):
        scope, _, name = _scoped(k).rpartition(".")
        if scope == "impl" or (scope == "" and name in impl_fields):
            if name not in impl_fields:
                raise ValueError(f"unknown config field {k!r}; ModelConfig.impl fields: {sorted(impl_fields)}")
            impl_kw[name] = _parse(v, getattr(model.impl, name), k) if isinstance(v, str) else v
            applied[f"impl.{name}"] = impl_kw[name]
            continue
        if scope not in ("", "model", "train", "targets"):
            raise ValueError(f"unknown config field {k!r}; eval takes test-time model fields: {allowed}")
        if scope in ("train", "targets") or (scope == "" and name in train_only - model_fields):
            raise ValueError(f"config field {k!r} is a training setting; eval takes test-time model fields: "
                             f"{allowed}")
        if name not in model_fields:
            raise ValueError(f"unknown config field {k!r}; eval takes test-time model fields: {allowed}")
        if name not in EVAL_FIELDS:
            why = ("is used in training only" if name.endswith("_train") or name in ("head_dropout", "frozen_stages")
                   else "fixes the trained model's architecture or parameters")
            raise ValueError(f"ModelConfig.{name} {why}; eval takes test-time model fields: {allowed}")
        applied[name] = _parse(v, getattr(model, name), k) if isinstance(v, str) else v
    kw = {n: v for n, v in applied.items() if not n.startswith("impl.")}
    if impl_kw:
        kw["impl"] = model.impl.replace(**impl_kw)
    return (model.replace(**kw) if kw else model), applied


def config_to_dict(cfg: TrainConfig) -> dict:
    """JSON-serialisable dict of a TrainConfig (nested model/targets dicts)."""
    d = {f.name: getattr(cfg, f.name) for f in fields(cfg) if f.name not in ("model", "targets")}
    d["lr_decay_epochs"] = list(d["lr_decay_epochs"])
    d["model"] = cfg.model.to_dict()
    d["targets"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg.targets).items()}
    return d


def config_from_dict(d: dict) -> TrainConfig:
    """Inverse of :func:`config_to_dict`. Raises ValueError on unknown fields."""
    d = dict(d)
    model = ModelConfig.from_dict(d.pop("model"))
    tk = {f.name for f in fields(TargetConfig)}
    t = d.pop("targets")
    if set(t) - tk:
        raise ValueError(f"unknown TargetConfig fields {sorted(set(t) - tk)}")
    targets = TargetConfig(**t)
    known = {f.name for f in fields(TrainConfig)}
    if set(d) - known:
        raise ValueError(f"unknown TrainConfig fields {sorted(set(d) - known)}")
    return TrainConfig(model=model, targets=targets, **d)
