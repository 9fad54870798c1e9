"""Model configuration: the `ModelConfig` dataclass, `default_config()` and presets by name.

Presets map the rows of the seed paper's Table 4 (Xiao et al. 2020) onto one configurable Faster R-CNN:

================================  =========  ==========  ==========================================
preset                            features   head        Table 4 row
================================  =========  ==========  ==========================================
``vgg16_c4_2fc``                  conv4_3    2fc         "Baseline from He et al." (RPN, C4)
``vgg16_c5_2fc``                  conv5_3    2fc         "Baseline with conv5" (classic Faster R-CNN)
``vgg16_c4c5_2fc``                fusion     2fc         "Baseline with conv4 and conv5" (the paper)
``vgg16_c4c5_fullyconv``          fusion     fullyconv   last row ("2 fully conv")
``vgg16_c4c5_1fc``                fusion     1fc         "replacing two fc layers with a single layer"
``tiny``                          fusion     2fc         width 1/16, 256-wide head, 128 px: CPU tests
================================  =========  ==========  ==========================================

Any field can be overridden: ``get_preset(name, width=0.5)`` or ``jaxdet.build(name, K, rngs, width=0.5)``;
the implementation section too: ``get_preset(name, impl={"relu_pool": "separate"})``.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import Any, Callable

VGG16_LAYERS: tuple[str, ...] = (
    "conv1_1", "conv1_2",
    "conv2_1", "conv2_2",
    "conv3_1", "conv3_2", "conv3_3",
    "conv4_1", "conv4_2", "conv4_3",
    "conv5_1", "conv5_2", "conv5_3",
)
"""The 13 convolutions of VGG16 in torchvision's order (``features.0``, ``features.2``, ... ``features.28``)."""


def default_buckets(min_size: int, max_size: int, multiple: int = 32) -> tuple[tuple[int, int], ...]:
    """Padded (H, W) shape buckets that hold every image resized by (min_size, max_size).

    A resized image has shorter side <= min_size and longer side <= max_size, so the landscape bucket
    (min_size, max_size) and its transpose hold all of them; a square and a 4:3 pair of buckets in between
    keep padding (wasted FLOPs) small for the common camera shapes. Sides are rounded up to ``multiple``
    (32: every stride-16 map and the stride-8 fusion stay exact 2x multiples).
    """
    def up(v: float) -> int:
        return int(-(-int(round(v)) // multiple) * multiple)

    short, long_ = up(min_size), up(max_size)
    mid = up(min(max_size, min_size * 4 / 3))
    out = [(short, short)]
    if short < mid < long_:
        out += [(short, mid), (mid, short)]
    if long_ > short:
        out += [(short, long_), (long_, short)]
    return tuple(out)


@dataclass(frozen=True)
class ImplConfig:
    """How the detector's ops run: implementation choices that leave the numbers as they are (up to float
    rounding where noted) and change speed or memory. A section of :class:`ModelConfig` (``cfg.impl``),
    hashable, so it is part of every jit cache key the config is static in, and saved with the model.

      conv1: conv + bias + ReLU of a thin-input layer without norm (VGG's conv1_1 on RGB): "auto"
        (:func:`jaxdet.ops.conv3x3_relu`, a Pallas kernel on an NVIDIA GPU, XLA's convolution elsewhere) or
        "xla" (``nnx.Conv`` then ReLU; the same numbers up to float32 rounding).
      conv1_variant: the kernel's form, "dot" (im2col tile + tensor-core product) or "rank1" (9 x Cin rank-1
        updates on the CUDA cores; slower, kept for comparison).
      conv1_tile: output pixels per kernel program along W: 0 (the first of 128 / 64 / 32 that divides W) or
        one of 32, 64, 128, 256 (the kernel applies only where it divides W).
      conv1_warps: Triton warps per program of the kernel and its weight-gradient kernel (4).
      conv1_bwd: conv1_1's kernel and bias gradients where the kernel runs: "kernel" (a Pallas kernel) or "xla"
        (the ReLU mask, then XLA's transposed convolution: cuDNN on a GPU).
      relu_pool: a stage's last ReLU and the pool after it: "fused" (:func:`jaxdet.ops.relu_max_pool_2x2`:
        the backward keeps one int8 per pooled output, not the full-resolution ReLU output) or "separate"
        (:func:`jaxdet.ops.relu` then :func:`jaxdet.ops.max_pool_2x2`); the same values and gradients bit for
        bit, and the same compiled inference (undifferentiated, the fused op is the separate ops). H100, bf16
        batch-8 train step: 26.0 ms fused, 27.6 separate.
      pool_bwd: how :func:`jaxdet.ops.max_pool_2x2`'s backward finds each window's first maximum: "slices",
        "reduce" (the same gradient bit for bit) or "xla" (``lax.reduce_window``: XLA's select_and_scatter).
      relu_grad: :func:`jaxdet.ops.relu`'s gradient from its "output" (a train step keeps no pre-activations)
        or its "input" (``jax.nn.relu``); the same gradient.
      rpn_nms_method: the RPN's NMS method (:func:`jaxdet.ops.nms`'s ``method``: "auto", "blocked",
        "fixpoint", "fixpoint_unrolled", "fixpoint_bool", "rank", "greedy"); all give the same proposals.
      nms_block, nms_fast_sweeps, nms_remainder_sweeps: the "blocked" hard NMS's block size and sweeps per
        window on a GPU (:func:`jaxdet.ops.nms`; the RPN's NMS and hard post-processing NMS); exact whatever
        the values.
    """

    conv1: str = "auto"
    conv1_variant: str = "dot"
    conv1_tile: int = 0
    conv1_warps: int = 4
    conv1_bwd: str = "kernel"
    relu_pool: str = "fused"
    pool_bwd: str = "slices"
    relu_grad: str = "output"
    rpn_nms_method: str = "auto"
    nms_block: int = 1024
    nms_fast_sweeps: int = 8
    nms_remainder_sweeps: int = 64

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first bad field (``ModelConfig.impl.<name>``)."""
        choices = {"conv1": ("auto", "xla"), "conv1_variant": ("dot", "rank1"), "conv1_tile": (0, 32, 64, 128, 256),
                   "conv1_warps": (1, 2, 4, 8, 16), "conv1_bwd": ("kernel", "xla"),
                   "relu_pool": ("fused", "separate"), "pool_bwd": ("slices", "reduce", "xla"),
                   "relu_grad": ("output", "input"),
                   "rpn_nms_method": ("auto", "blocked", "fixpoint", "fixpoint_unrolled", "fixpoint_bool", "rank",
                                      "greedy")}
        for name, options in choices.items():
            v = getattr(self, name)
            if v not in options or isinstance(v, bool):
                raise ValueError(f"ModelConfig.impl.{name}={v!r}; expected one of {options}")
        for name in ("nms_block", "nms_fast_sweeps", "nms_remainder_sweeps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"ModelConfig.impl.{name}={v!r} must be an int >= 1")

    def replace(self, **overrides: Any) -> "ImplConfig":
        """A copy with fields replaced; unknown names raise ValueError."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown ModelConfig.impl field(s) {unknown}; known: {sorted(known)}")
        return dataclasses.replace(self, **overrides)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ImplConfig":
        """Inverse of ``dataclasses.asdict``; missing fields take their defaults. Raises ValueError on
        unknown fields."""
        if not isinstance(d, dict):
            raise ValueError(f"ModelConfig.impl must be a dict of fields, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown ModelConfig.impl field(s) {unknown}; known: {sorted(known)}")
        return cls(**d)


@dataclass(frozen=True)
class ModelConfig:
    """Every knob of the detector. Lengths in pixels; sizes are static (they fix compiled shapes).

    Backbone
      width: multiplier of every VGG16 conv width (the paper's "reducing the width"); channels are
        ``max(1, round(c * width))``. The fusion / RPN channels scale with it too.
      norm: "none" (ImageNet VGG16), "batch" (torchvision's vgg16_bn layout) or "group" (from scratch).
      group_norm_groups: groups for norm="group" (reduced to a divisor of the channel count).
      frozen_stages: leading VGG16 stages (0-5) whose convolutions are not trained: no gradient flows below
        the end of stage ``frozen_stages`` (the backward pass skips them) and the optimizer leaves their
        parameters as they are. None (default): the training run decides
        (:func:`jaxdet.train_config.resolve_frozen_stages`): 2 (conv1_x and conv2_x frozen) when it starts from ImageNet weights, the recipe of tf-faster-rcnn (the
        seed's base code), py-faster-rcnn and torchvision's pretrained default, else 0 (every layer, as from
        scratch); the model itself treats None as 0. No effect at inference. A value > 0 needs norm "none" or
        "group" (BatchNorm's running statistics would still move).
      drop_convs: names from VGG16_LAYERS to remove (the paper's "removing the convolutional layer"); the
        first conv of a stage cannot be dropped (it changes the channel count). "conv4_3"/"conv5_3" in the
        backbone's output then name the last remaining conv of stages 4/5.
    Features read by the RPN and the RoI head
      features: "c4" (conv4_3), "c5" (conv5_3) or "c4c5" (the paper's fusion).
      fusion_stride: 16 (default: conv4_3 max-pooled 2x2, like pool4) or 8 (conv5_3 upsampled
        bilinearly); applies to "c4" and "c4c5"; "c5" is always stride 16. See jaxdet.models.fusion.
      fusion_scale_init: initial per-channel scale after the L2 normalisation (20, as ParseNet/ION/SSD).
      fusion_channels: output channels of the fusion's 1x1 conv before the width multiplier (512).
    RPN
      anchor_sizes, anchor_ratios: 3 x 3 = 9 anchors per position; ratio = h / w.
      rpn_pre_nms_top_n_train/test, rpn_nms_threshold, rpn_post_nms_top_n_train/test, rpn_min_size.
    RoI head
      roi_op: "pool" (max, as the paper) or "align"; roi_size: 7; roi_sampling_ratio (align only, > 0);
      roi_aligned (align only: the half-pixel shift).
      head: "2fc" (fc6/fc7 of head_dim, dropout), "1fc" or "fullyconv"; head_dim 4096; head_dropout 0.5;
      head_conv_dim: channels of the fullyconv head's two 3x3 convs (default: the feature channels).
    Post-processing
      nms: "soft" (linear soft-NMS, eq. (8)) or "hard"; soft_nms_method "linear"|"gaussian";
      soft_nms_threshold T=0.3 (linear rescales at IoU >= T, as eq. (8)); soft_nms_sigma (gaussian);
      nms_threshold (hard NMS suppresses at IoU > 0.5, strictly, as torchvision; eq. (7) writes >=);
      score_threshold: 0.001 (soft-NMS drops rescored boxes below it; hard NMS drops inputs below it);
      pre_nms_detections: (box, class) candidates kept by score before the per-class NMS;
      max_detections: 100 per image.
    Precision
      dtype: "float32" or "bfloat16": compute dtype of convs and fcs; params stay float32, as do the
        L2 normalisation, logits, softmax and box decoding.
    Inference preprocessing (jaxdet.data.transforms / jaxdet.Detector)
      min_size 600, max_size 1000; buckets: padded (H, W) shapes; empty = default_buckets(min, max).
    Implementation
      impl: :class:`ImplConfig`, how the ops run (kernels, backward forms, NMS sweeps); a dict is converted.
        A model saved without it (an older meta.json) loads with the defaults.
    """

    # backbone
    backbone: str = "vgg16"
    width: float = 1.0
    norm: str = "none"
    group_norm_groups: int = 32
    drop_convs: tuple[str, ...] = ()
    frozen_stages: int | None = None
    # features
    features: str = "c4c5"
    fusion_stride: int = 16
    fusion_scale_init: float = 20.0
    fusion_channels: int = 512
    # rpn
    anchor_sizes: tuple[float, ...] = (128.0, 256.0, 512.0)
    anchor_ratios: tuple[float, ...] = (0.5, 1.0, 2.0)
    rpn_pre_nms_top_n_train: int = 12000
    rpn_pre_nms_top_n_test: int = 6000
    rpn_nms_threshold: float = 0.7
    rpn_post_nms_top_n_train: int = 2000
    rpn_post_nms_top_n_test: int = 1000
    rpn_min_size: float = 1e-3
    # roi head
    roi_op: str = "pool"
    roi_size: int = 7
    roi_sampling_ratio: int = 2
    roi_aligned: bool = True
    head: str = "2fc"
    head_dim: int = 4096
    head_dropout: float = 0.5
    head_conv_dim: int = 0
    # post-processing
    nms: str = "soft"
    soft_nms_method: str = "linear"
    soft_nms_threshold: float = 0.3
    soft_nms_sigma: float = 0.5
    nms_threshold: float = 0.5
    score_threshold: float = 0.001
    pre_nms_detections: int = 2000
    max_detections: int = 100
    # precision
    dtype: str = "float32"
    # inference preprocessing
    min_size: int = 600
    max_size: int = 1000
    buckets: tuple[tuple[int, int], ...] = field(default=())
    # implementation
    impl: ImplConfig = field(default_factory=ImplConfig)

    def __post_init__(self):
        if isinstance(self.impl, dict):
            object.__setattr__(self, "impl", ImplConfig.from_dict(self.impl))
        elif not isinstance(self.impl, ImplConfig):
            raise ValueError(f"ModelConfig.impl must be an ImplConfig or a dict, got {type(self.impl).__name__}")
        # Lists from JSON (checkpoints) become tuples so the config stays hashable (it is static under jit).
        for name in ("drop_convs", "anchor_sizes", "anchor_ratios"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        object.__setattr__(self, "buckets", tuple(tuple(int(v) for v in b) for b in self.buckets))
        self.validate()

    @property
    def num_anchors(self) -> int:
        return len(self.anchor_sizes) * len(self.anchor_ratios)

    @property
    def feature_stride(self) -> int:
        return 16 if self.features == "c5" else int(self.fusion_stride)

    @property
    def shape_buckets(self) -> tuple[tuple[int, int], ...]:
        return self.buckets or default_buckets(self.min_size, self.max_size)

    def channels(self, c: int) -> int:
        """Width-scaled channel count."""
        return max(1, int(round(c * self.width)))

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent field."""
        def choice(name, options):
            if getattr(self, name) not in options:
                raise ValueError(f"ModelConfig.{name}={getattr(self, name)!r}; expected one of {options}")

        choice("backbone", ("vgg16",))
        choice("norm", ("none", "batch", "group"))
        choice("features", ("c4", "c5", "c4c5"))
        choice("fusion_stride", (8, 16))
        choice("roi_op", ("pool", "align"))
        choice("head", ("2fc", "1fc", "fullyconv"))
        choice("nms", ("soft", "hard"))
        choice("soft_nms_method", ("linear", "gaussian"))
        choice("dtype", ("float32", "bfloat16"))
        if not self.width > 0:
            raise ValueError(f"ModelConfig.width={self.width!r} must be > 0")
        fs = self.frozen_stages
        if fs is not None and not (isinstance(fs, int) and 0 <= fs <= 5):
            raise ValueError(f"ModelConfig.frozen_stages={fs!r} must be None (decided by the training run) or an "
                             f"int in 0..5 (VGG16 stages)")
        if self.frozen_stages and self.norm == "batch":
            raise ValueError("ModelConfig.frozen_stages > 0 needs norm 'none' or 'group': BatchNorm's running "
                             "statistics of the frozen stages would still update")
        for name in self.drop_convs:
            if name not in VGG16_LAYERS:
                raise ValueError(f"ModelConfig.drop_convs: unknown layer {name!r}; expected names from {VGG16_LAYERS}")
            if name.endswith("_1"):
                raise ValueError(f"ModelConfig.drop_convs: {name!r} is the first conv of its stage and changes "
                                 "the channel count; it cannot be dropped")
        for name in ("rpn_pre_nms_top_n_train", "rpn_pre_nms_top_n_test", "rpn_post_nms_top_n_train",
                     "rpn_post_nms_top_n_test", "roi_size", "head_dim", "pre_nms_detections", "max_detections",
                     "fusion_channels", "min_size", "max_size", "group_norm_groups"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ModelConfig.{name}={getattr(self, name)!r} must be >= 1")
        if self.roi_op == "align" and self.roi_sampling_ratio < 1:
            raise ValueError("ModelConfig.roi_sampling_ratio must be >= 1 under jit (static sampling grid)")
        if self.head == "fullyconv" and self.roi_size < 5:
            raise ValueError("ModelConfig.roi_size must be >= 5 for head='fullyconv' (two valid 3x3 convs)")
        if not (len(self.anchor_sizes) and len(self.anchor_ratios)):
            raise ValueError("ModelConfig.anchor_sizes and anchor_ratios must be non-empty")
        if not (math.isfinite(float(self.soft_nms_sigma)) and float(self.soft_nms_sigma) > 0):
            raise ValueError(f"ModelConfig.soft_nms_sigma={self.soft_nms_sigma!r} must be a finite number > 0 "
                             f"(gaussian soft-NMS divides by it)")
        if not 0.0 <= self.head_dropout < 1.0:
            raise ValueError(f"ModelConfig.head_dropout={self.head_dropout!r} must be in [0, 1)")
        if self.min_size > self.max_size:
            raise ValueError(f"ModelConfig.min_size={self.min_size} > max_size={self.max_size}")
        for b in self.buckets:
            if len(b) != 2 or min(b) < 16:
                raise ValueError(f"ModelConfig.buckets entry {b!r} must be (H, W) with sides >= 16")

    def replace(self, **overrides: Any) -> "ModelConfig":
        """A copy with fields replaced; unknown names raise ValueError. ``impl`` may be an ImplConfig or a dict
        of ImplConfig fields to replace (``cfg.replace(impl={"relu_pool": "separate"})``)."""
        if isinstance(overrides.get("impl"), dict):
            overrides = dict(overrides, impl=self.impl.replace(**overrides["impl"]))
        known = {f.name for f in fields(self)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown ModelConfig field(s) {unknown}; known: {sorted(known)}")
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict (tuples become lists); ModelConfig.from_dict inverts it."""
        return {k: (list(map(list, v)) if k == "buckets" else list(v) if isinstance(v, tuple) else v)
                for k, v in dataclasses.asdict(self).items()}  # impl: a nested dict

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown ModelConfig field(s) {unknown} in config dict")
        return cls(**d)


def default_config() -> ModelConfig:
    """The paper's detector: VGG16, conv4_3 + conv5_3 fusion at stride 16, RoI max pool 7x7, 2fc, soft-NMS."""
    return ModelConfig()


def vgg16_c4_2fc() -> ModelConfig:
    return ModelConfig(features="c4")


def vgg16_c5_2fc() -> ModelConfig:
    return ModelConfig(features="c5")


def vgg16_c4c5_2fc() -> ModelConfig:
    return ModelConfig(features="c4c5")


def vgg16_c4c5_1fc() -> ModelConfig:
    return ModelConfig(features="c4c5", head="1fc")


def vgg16_c4c5_fullyconv() -> ModelConfig:
    return ModelConfig(features="c4c5", head="fullyconv")


def tiny() -> ModelConfig:
    """CPU-test sized: width 1/16, 256-wide head, few proposals, 128 px images in two buckets."""
    return ModelConfig(width=1 / 16, head_dim=256, rpn_pre_nms_top_n_train=600, rpn_pre_nms_top_n_test=300,
                       rpn_post_nms_top_n_train=64, rpn_post_nms_top_n_test=32, anchor_sizes=(16.0, 32.0, 64.0),
                       pre_nms_detections=200, max_detections=20, min_size=96, max_size=128,
                       buckets=((96, 128), (128, 96)))


_PRESETS: dict[str, Callable[[], ModelConfig]] = {
    "vgg16_c4_2fc": vgg16_c4_2fc,
    "vgg16_c5_2fc": vgg16_c5_2fc,
    "vgg16_c4c5_2fc": vgg16_c4c5_2fc,
    "vgg16_c4c5_1fc": vgg16_c4c5_1fc,
    "vgg16_c4c5_fullyconv": vgg16_c4c5_fullyconv,
    "tiny": tiny,
}


def presets() -> list[str]:
    """Names accepted by get_preset / jaxdet.build."""
    return list(_PRESETS)


def get_preset(name: str, **overrides: Any) -> ModelConfig:
    """The preset's ModelConfig with ``overrides`` applied. Raises ValueError for unknown names/fields."""
    if name not in _PRESETS:
        raise ValueError(f"unknown preset {name!r}; available: {presets()}")
    return _PRESETS[name]().replace(**overrides) if overrides else _PRESETS[name]()
