"""Region proposal network (Ren et al. 2015): 3x3 conv + ReLU, then 1x1 objectness and 1x1 box-delta convs,
and the static-shape proposal step (top-k, decode, clip, NMS, top-N).

Layout: the 1x1 convs emit [B, H, W, A] logits and [B, H, W, A*4] deltas; they are reshaped position-major
to [B, H*W*A] and [B, H*W*A, 4], the order of ``jaxdet.ops.generate_anchors`` (row y, column x, anchor a).
One logit per anchor (sigmoid objectness, as torchvision), deltas coded with weights (1, 1, 1, 1).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxdet import ops
from jaxdet.config import ModelConfig
from jaxdet.models.vgg import compute_dtype

RPN_BOX_WEIGHTS = (1.0, 1.0, 1.0, 1.0)


class RPNHead(nnx.Module):
    """``__call__(fmap [B,H,W,C]) -> (objectness [B,H*W*A] f32, deltas [B,H*W*A,4] f32)``."""

    def __init__(self, channels: int, num_anchors: int, cfg: ModelConfig, *, rngs: nnx.Rngs):
        dt = compute_dtype(cfg)
        init = nnx.initializers.normal(0.01)  # as Faster R-CNN / torchvision's RPNHead
        self.conv = nnx.Conv(channels, channels, (3, 3), padding=((1, 1), (1, 1)), dtype=dt,
                             param_dtype=jnp.float32, kernel_init=init, rngs=rngs)
        self.cls = nnx.Conv(channels, num_anchors, (1, 1), dtype=dt, param_dtype=jnp.float32,
                            kernel_init=init, rngs=rngs)
        self.bbox = nnx.Conv(channels, 4 * num_anchors, (1, 1), dtype=dt, param_dtype=jnp.float32,
                             kernel_init=init, rngs=rngs)
        self.num_anchors = num_anchors
        self.grad_from = cfg.impl.relu_grad

    def __call__(self, fmap: jax.Array) -> tuple[jax.Array, jax.Array]:
        if fmap.ndim != 4:
            raise ValueError(f"RPN expects a feature map [B,H,W,C], got shape {fmap.shape}")
        b, h, w, _ = fmap.shape
        t = ops.relu(self.conv(fmap), grad_from=self.grad_from)
        obj = self.cls(t).astype(jnp.float32).reshape(b, h * w * self.num_anchors)
        deltas = self.bbox(t).astype(jnp.float32).reshape(b, h * w * self.num_anchors, 4)
        return obj, deltas


def anchors_for(cfg: ModelConfig, feature_hw: tuple[int, int]) -> jax.Array:
    """[H*W*A, 4] float32 anchors in input pixels for a feature map of ``feature_hw`` (static)."""
    return ops.generate_anchors(tuple(int(v) for v in feature_hw), cfg.feature_stride,
                                tuple(cfg.anchor_sizes), tuple(cfg.anchor_ratios))


def nms_knobs(cfg: ModelConfig) -> dict:
    """The "blocked" hard NMS's speed knobs from ``cfg.impl`` as :func:`jaxdet.ops.nms` keyword arguments."""
    im = cfg.impl
    return dict(block=im.nms_block, fast_sweeps=im.nms_fast_sweeps, remainder_sweeps=im.nms_remainder_sweeps)


def propose(cfg: ModelConfig, objectness: jax.Array, deltas: jax.Array, anchors: jax.Array,
            image_hw: jax.Array, *, training: bool) -> tuple[jax.Array, jax.Array]:
    """Proposals per image, fixed count P = rpn_post_nms_top_n_{train,test}.

    objectness [B,N] logits, deltas [B,N,4], anchors [N,4], image_hw [B,2] float (valid height, width of each
    padded image, pixels). Per image: top-k (rpn_pre_nms_top_n) by objectness, decode (weights 1,1,1,1, the
    dw/dh clamp of ops.decode_boxes), clip to the image's valid region, drop boxes with a side below
    rpn_min_size, NMS at rpn_nms_threshold, keep the best P in descending score order.
    Returns (boxes [B,P,4] float32, valid [B,P] bool); invalid rows are zero boxes. Gradients are stopped
    (the approximate joint training of Faster R-CNN). Raises ValueError on inconsistent shapes.
    """
    if objectness.ndim != 2 or deltas.shape != objectness.shape + (4,):
        raise ValueError(f"propose: objectness [B,N] and deltas [B,N,4] expected, got {objectness.shape}, "
                         f"{deltas.shape}")
    if anchors.shape != (objectness.shape[1], 4):
        raise ValueError(f"propose: anchors {anchors.shape} do not match N={objectness.shape[1]}")
    image_hw = jnp.asarray(image_hw, jnp.float32)
    if image_hw.shape != (objectness.shape[0], 2):
        raise ValueError(f"propose: image_hw must be [B,2], got {image_hw.shape}")
    n = objectness.shape[1]
    pre = min(int(cfg.rpn_pre_nms_top_n_train if training else cfg.rpn_pre_nms_top_n_test), n)
    post = int(cfg.rpn_post_nms_top_n_train if training else cfg.rpn_post_nms_top_n_test)
    objectness = jax.lax.stop_gradient(objectness.astype(jnp.float32))
    deltas = jax.lax.stop_gradient(deltas.astype(jnp.float32))
    anchors = jnp.asarray(anchors, jnp.float32)

    def one(obj, dl, hw):
        scores, idx = jax.lax.top_k(obj, pre)
        boxes = ops.decode_boxes(dl[idx], anchors[idx], RPN_BOX_WEIGHTS)
        boxes = ops.clip_boxes(boxes, hw)
        wh = boxes[:, 2:] - boxes[:, :2]
        ok = jnp.all(wh >= cfg.rpn_min_size, axis=-1) & jnp.isfinite(scores)
        scores = jnp.where(ok, scores, -jnp.inf)
        keep, _ = ops.nms(boxes, scores, cfg.rpn_nms_threshold, post, valid=ok, method=cfg.impl.rpn_nms_method,
                          **nms_knobs(cfg))
        valid = keep >= 0
        out = jnp.where(valid[:, None], boxes[jnp.maximum(keep, 0)], 0.0)
        return out, valid

    return jax.vmap(one)(objectness, deltas, image_hw)
