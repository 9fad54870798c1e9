"""RoI feature extraction (7x7 max RoI pooling or RoIAlign) and the box heads of Table 4.

* ``2fc``: flatten 7x7xC -> fc6 (head_dim, ReLU, dropout) -> fc7 (head_dim, ReLU, dropout), as Faster R-CNN's
  VGG16 head; fc6/fc7 can start from ImageNet's classifier.0/.3 (jaxdet.weights).
* ``1fc``: flatten -> one fc (head_dim, ReLU, dropout): the paper's "replacing two fully connected layers
  with a single layer".
* ``fullyconv``: two 3x3 valid convs (head_conv_dim, ReLU) on the pooled 7x7 map (-> 5x5 -> 3x3), then the
  spatial mean: the paper's "2 fully conv" row. At C=512 it has 4.7M parameters instead of fc6+fc7's 119.6M
  and ~2/3 of their FLOPs per RoI.

All end in two linear predictors: K+1 class logits (index 0 = background) and class-specific deltas
[K+1, 4] coded with weights (10, 10, 5, 5) relative to the RoI.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import nnx

from jaxdet import ops
from jaxdet.config import ModelConfig
from jaxdet.models.vgg import compute_dtype

HEAD_BOX_WEIGHTS = (10.0, 10.0, 5.0, 5.0)


def roi_features(cfg: ModelConfig, fmap: jax.Array, rois: jax.Array) -> jax.Array:
    """fmap [B,H,W,C], rois [B,R,4] (input pixels) -> [B*R, s, s, C] pooled features (s = cfg.roi_size), in
    fmap's dtype. Image b's RoIs read only image b's map."""
    if fmap.ndim != 4 or rois.ndim != 3 or rois.shape[0] != fmap.shape[0] or rois.shape[-1] != 4:
        raise ValueError(f"roi_features: fmap [B,H,W,C] and rois [B,R,4] expected, got {fmap.shape}, "
                         f"{rois.shape}")
    b, r, _ = rois.shape
    boxes = rois.astype(jnp.float32)
    scale = 1.0 / cfg.feature_stride
    size = (cfg.roi_size, cfg.roi_size)
    # Per-image RoIs ([B, R, 4], no batch index): roi_align's separable-matmul backward then runs on each
    # image's map alone instead of over all B maps' rows.
    if cfg.roi_op == "pool":
        # Proposals are clipped to the image, which is at most the map's size (+1 cell where the backbone
        # floors) times the stride: that bounds every bin (7 x 11 cells on a 38 x 64 map), so the range-max
        # table needs 3 x 4 levels instead of 6 x 7 (the CPU's path; a GPU runs the direct kernel, which needs no
        # bound). Any longer bin still gets the exact max (roi_pool's fallback).
        max_bin = ops.roi_pool_max_bin((fmap.shape[1] + 1, fmap.shape[2] + 1), size)
        pooled = ops.roi_pool(fmap, boxes, None, size, scale, max_bin=max_bin)
    else:
        pooled = ops.roi_align(fmap, boxes, None, size, scale, cfg.roi_sampling_ratio, cfg.roi_aligned)
    return pooled.reshape(b * r, *pooled.shape[2:])


class BoxHead(nnx.Module):
    """``__call__(pooled [M,s,s,C]) -> (cls_logits [M,K+1] f32, box_deltas [M,K+1,4] f32)``."""

    def __init__(self, channels: int, num_classes: int, cfg: ModelConfig, *, rngs: nnx.Rngs):
        dt = compute_dtype(cfg)
        self.kind = cfg.head
        self.num_classes = num_classes
        s = cfg.roi_size
        kw = dict(dtype=dt, param_dtype=jnp.float32, rngs=rngs)
        if cfg.head in ("2fc", "1fc"):
            self.fc6 = nnx.Linear(s * s * channels, cfg.head_dim, **kw)
            self.fc7 = nnx.Linear(cfg.head_dim, cfg.head_dim, **kw) if cfg.head == "2fc" else None
            rep = cfg.head_dim
        else:
            cd = cfg.head_conv_dim or channels
            self.conv1 = nnx.Conv(channels, cd, (3, 3), padding="VALID", **kw)
            self.conv2 = nnx.Conv(cd, cd, (3, 3), padding="VALID", **kw)
            rep = cd
        self.dropout = nnx.Dropout(cfg.head_dropout, rngs=rngs)
        self.grad_from = cfg.impl.relu_grad
        # Predictor init as Faster R-CNN: std 0.01 for scores, 0.001 for deltas.
        self.cls = nnx.Linear(rep, num_classes + 1, kernel_init=nnx.initializers.normal(0.01), **kw)
        self.bbox = nnx.Linear(rep, 4 * (num_classes + 1), kernel_init=nnx.initializers.normal(0.001), **kw)

    def __call__(self, pooled: jax.Array) -> tuple[jax.Array, jax.Array]:
        m = pooled.shape[0]
        relu = functools.partial(ops.relu, grad_from=self.grad_from)
        if self.kind in ("2fc", "1fc"):
            # (h, w, c) flatten order; jaxdet.weights permutes torch's (c, h, w) fc6 rows to it.
            x = self.dropout(relu(self.fc6(pooled.reshape(m, -1))))
            if self.fc7 is not None:
                x = self.dropout(relu(self.fc7(x)))
        else:
            x = relu(self.conv2(relu(self.conv1(pooled))))
            x = jnp.mean(x.astype(jnp.float32), axis=(1, 2)).astype(x.dtype)
        logits = self.cls(x).astype(jnp.float32)
        deltas = self.bbox(x).astype(jnp.float32).reshape(m, self.num_classes + 1, 4)
        return logits, deltas
