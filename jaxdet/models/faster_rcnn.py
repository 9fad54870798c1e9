"""Faster R-CNN (Ren et al. 2015) with the paper's conv4_3 + conv5_3 fusion, as one flax.nnx module.

    images [B,H,W,3] (normalized) -> backbone (VGG16) -> features (c4 | c5 | c4c5 fusion) -> fmap [B,Hf,Wf,C]
    fmap -> rpn -> (objectness, deltas) -> propose (top-k, decode, clip to image_hw, NMS 0.7, top-N)
    fmap, proposals -> RoI pool 7x7 -> box head (2fc | 1fc | fullyconv) -> class logits, class deltas
    -> detect: softmax, decode (10,10,5,5), clip, per-class soft-NMS (or hard NMS), top max_detections.

Everything has static shapes: padded images carry ``image_hw`` (their valid height/width), proposals and
detections carry a validity mask / count. ``detect_batch`` is jit-able end to end (no host round trips).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from jaxdet import ops
from jaxdet.config import ModelConfig, get_preset
from jaxdet.models.fusion import Fusion
from jaxdet.models.heads import HEAD_BOX_WEIGHTS, BoxHead, roi_features
from jaxdet.models.rpn import RPNHead, anchors_for, nms_knobs, propose
from jaxdet.models.vgg import VGG16, max_pool_2x2


class FasterRCNN(nnx.Module):
    """The detector. ``num_classes`` K excludes the background (class logits have K+1 columns, 0 = bg).

    Attributes: ``config`` (ModelConfig), ``backbone`` (VGG16), ``fusion`` (Fusion or None), ``rpn``
    (RPNHead), ``box_head`` (BoxHead), ``feature_stride`` (int), ``feature_channels`` (int).
    Modes: ``model.train()`` / ``model.eval()`` switch dropout and BatchNorm (nnx); a new model is in
    train mode.
    """

    def __init__(self, config: ModelConfig, num_classes: int, *, rngs: nnx.Rngs):
        if not isinstance(config, ModelConfig):
            raise TypeError(f"config must be a ModelConfig, got {type(config).__name__}")
        if int(num_classes) < 1:
            raise ValueError(f"num_classes must be >= 1 (background excluded), got {num_classes}")
        self.config = config
        self.num_classes = int(num_classes)
        stages = 4 if config.features == "c4" else 5
        self.backbone = VGG16(config, stages=stages, rngs=rngs)
        c4 = config.channels(512)
        if config.features == "c4c5":
            self.fusion = Fusion(c4, self.backbone.out_channels, config, rngs=rngs)
            channels = self.fusion.out_channels
        else:
            self.fusion = None
            channels = self.backbone.out_channels
        self.feature_stride = config.feature_stride
        self.feature_channels = channels
        self.rpn = RPNHead(channels, config.num_anchors, config, rngs=rngs)
        self.box_head = BoxHead(channels, self.num_classes, config, rngs=rngs)

    # -- stages --------------------------------------------------------------------------------------
    def features(self, images: jax.Array) -> jax.Array:
        """images [B,H,W,3] normalized float -> fmap [B,Hf,Wf,C] at ``feature_stride`` (compute dtype)."""
        cfg = self.config
        if cfg.features == "c4":
            x = self.backbone(images)["conv4_3"]
            return max_pool_2x2(x, cfg.impl) if cfg.fusion_stride == 16 else x
        feats = self.backbone(images)
        if cfg.features == "c5":
            return feats["conv5_3"]
        return self.fusion(feats["conv4_3"], feats["conv5_3"])

    def anchors(self, feature_hw: tuple[int, int]) -> jax.Array:
        """[Hf*Wf*A, 4] float32 anchors (input pixels), rows aligned with ``rpn``'s outputs."""
        return anchors_for(self.config, feature_hw)

    def propose(self, objectness: jax.Array, deltas: jax.Array, anchors: jax.Array, image_hw: jax.Array,
                training: bool = False) -> tuple[jax.Array, jax.Array]:
        """See jaxdet.models.rpn.propose: -> (boxes [B,P,4] float32, valid [B,P] bool), gradients stopped."""
        return propose(self.config, objectness, deltas, anchors, image_hw, training=training)

    def head(self, fmap: jax.Array, rois: jax.Array) -> tuple[jax.Array, jax.Array]:
        """fmap [B,Hf,Wf,C], rois [B,R,4] (input pixels) -> (cls_logits [B,R,K+1] f32,
        box_deltas [B,R,K+1,4] f32, coded with weights (10,10,5,5) relative to the RoIs)."""
        b, r, _ = rois.shape
        pooled = roi_features(self.config, fmap, jax.lax.stop_gradient(rois))
        logits, deltas = self.box_head(pooled)
        return logits.reshape(b, r, -1), deltas.reshape(b, r, self.num_classes + 1, 4)

    # -- inference -----------------------------------------------------------------------------------
    def detect_batch(self, images: jax.Array, image_hw: jax.Array | None = None) -> dict[str, jax.Array]:
        """End-to-end inference, jit-able. Call ``model.eval()`` first (dropout).

        images [B,H,W,3] float normalized (jaxdet.data.transforms.normalize), padded at the bottom/right;
        image_hw [B,2] float (valid h, w in pixels; default: the full H, W).
        Returns dict: boxes [B,D,4] float32 (pixels of ``images``, clipped to image_hw), scores [B,D] float32,
        labels [B,D] int32 in 0..K-1 (foreground classes), num [B] int32 (valid rows; the rest are
        padding: boxes/scores 0, labels -1); D = config.max_detections.
        Raises ValueError on bad shapes.
        """
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"detect_batch expects images [B,H,W,3], got shape {images.shape}")
        b, h, w, _ = images.shape
        if image_hw is None:
            image_hw = jnp.tile(jnp.asarray([[h, w]], jnp.float32), (b, 1))
        image_hw = jnp.asarray(image_hw, jnp.float32)
        if image_hw.shape != (b, 2):
            raise ValueError(f"image_hw must be [B,2] = [{b},2], got {image_hw.shape}")
        fmap = self.features(images)
        obj, dl = self.rpn(fmap)
        anchors = self.anchors(fmap.shape[1:3])
        rois, roi_valid = self.propose(obj, dl, anchors, image_hw, training=False)
        logits, deltas = self.head(fmap, rois)
        return postprocess(self.config, logits, deltas, rois, roi_valid, image_hw)


def postprocess(cfg: ModelConfig, cls_logits: jax.Array, box_deltas: jax.Array, rois: jax.Array,
                roi_valid: jax.Array, image_hw: jax.Array) -> dict[str, jax.Array]:
    """Per-image detections from head outputs (shapes as FasterRCNN.head / propose).

    Softmax over K+1; every (RoI, foreground class) pair is a candidate with that class's score; invalid
    RoIs and scores below ``score_threshold`` are masked; the best ``pre_nms_detections`` candidates are
    decoded (weights 10,10,5,5) and clipped to image_hw, degenerate boxes dropped, then class-aware
    soft-NMS (linear/gaussian, T = soft_nms_threshold, rescored boxes under score_threshold dropped) or
    hard NMS (nms_threshold) keeps at most ``max_detections`` in descending score order.
    """
    b, r, k1 = cls_logits.shape
    k = k1 - 1
    probs = jax.nn.softmax(cls_logits.astype(jnp.float32), axis=-1)[:, :, 1:]  # [B,R,K]
    ok = roi_valid[:, :, None] & (probs >= cfg.score_threshold)
    masked = jnp.where(ok, probs, -1.0).reshape(b, r * k)
    top = min(int(cfg.pre_nms_detections), r * k)
    d = int(cfg.max_detections)

    def one(scores_flat, deltas, boxes_r, hw):
        s, idx = jax.lax.top_k(scores_flat, top)
        ri, ci = idx // k, idx % k
        dsel = deltas[ri, ci + 1]
        boxes = ops.clip_boxes(ops.decode_boxes(dsel, boxes_r[ri], HEAD_BOX_WEIGHTS), hw)
        wh = boxes[:, 2:] - boxes[:, :2]
        valid = (s >= 0.0) & jnp.all(wh > 1e-2, axis=-1)
        s = jnp.where(valid, s, 0.0)
        labels = ci.astype(jnp.int32)
        if cfg.nms == "soft":
            keep, kscores, num = ops.batched_soft_nms(
                boxes, s, labels, method=cfg.soft_nms_method, iou_threshold=cfg.soft_nms_threshold,
                sigma=cfg.soft_nms_sigma, score_threshold=cfg.score_threshold, max_output=d, valid=valid)
        else:
            keep, num = ops.batched_nms(boxes, s, labels, cfg.nms_threshold, d, valid=valid, **nms_knobs(cfg))
            kscores = jnp.where(keep >= 0, s[jnp.maximum(keep, 0)], 0.0)
        m = keep >= 0
        kk = jnp.maximum(keep, 0)
        return {"boxes": jnp.where(m[:, None], boxes[kk], 0.0),
                "scores": jnp.where(m, kscores, 0.0).astype(jnp.float32),
                "labels": jnp.where(m, labels[kk], -1).astype(jnp.int32),
                "num": jnp.sum(m).astype(jnp.int32)}

    return jax.vmap(one)(masked, box_deltas.astype(jnp.float32), rois.astype(jnp.float32),
                         jnp.asarray(image_hw, jnp.float32))


def cast_for_inference(model: FasterRCNN) -> nnx.State:
    """The model's state (``nnx.state(model)``) with the kernels and biases of every convolution and linear
    layer that computes in bfloat16 stored as bfloat16, for inference (``nnx.merge(graphdef, state)``;
    training keeps float32 master weights). The model itself is not modified. Each such layer casts its
    float32 parameters to bfloat16 on every call anyway, so the detections are bitwise the same and the
    weights take half the memory (278 MB instead of 555 MB for the full detector). Speed is unchanged: on an
    H100 the full detector ran 626.8 img/s with it and 628.3 without (batch 8, BENCHMARKS.md): XLA already
    fuses the per-call cast into its consumers. Layers computing in float32, the
    fusion's L2-normalization scale and norm layers keep their dtype; a float32 model's state is returned
    as it is."""
    cast = {tuple(path) for path, m in nnx.iter_modules(model)
            if isinstance(m, (nnx.Conv, nnx.Linear)) and m.dtype == jnp.bfloat16}

    def leaf(path, x):
        keys = tuple(getattr(k, "key", getattr(k, "idx", None)) for k in path
                     if not isinstance(k, jax.tree_util.GetAttrKey))
        hit = keys[-1:] in (("kernel",), ("bias",)) and keys[:-1] in cast and jnp.issubdtype(x.dtype, jnp.floating)
        return x.astype(jnp.bfloat16) if hit else x

    return jax.tree_util.tree_map_with_path(leaf, nnx.state(model))


def build(preset: str | ModelConfig = "vgg16_c4c5_2fc", num_classes: int = 80, rngs: nnx.Rngs | None = None,
          **overrides: Any) -> FasterRCNN:
    """Build a detector from a preset name (jaxdet.presets()) or a ModelConfig, with field overrides.

    num_classes K excludes the background. rngs default nnx.Rngs(0). Raises ValueError for an unknown preset
    or field.
    """
    if isinstance(preset, ModelConfig):
        cfg = preset.replace(**overrides) if overrides else preset
    elif isinstance(preset, str):
        cfg = get_preset(preset, **overrides)
    else:
        raise TypeError(f"preset must be a name or a ModelConfig, got {type(preset).__name__}")
    return FasterRCNN(cfg, num_classes, rngs=rngs if rngs is not None else nnx.Rngs(0))
