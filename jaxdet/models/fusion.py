"""The paper's conv4_3 + conv5_3 feature fusion (seed, after Figure 3; ParseNet / ION / HyperNet style).

    conv4_3 --L2-normalise over channels, x learnable per-channel scale (init 20)--+
                                                                                  +-- concat -- 1x1 conv -- ReLU
    conv5_3 -----------------------------(brought to the same resolution)--------+      (-> 512 * width ch)

conv4_3's activations are an order of magnitude larger than conv5_3's in an ImageNet VGG16; the L2
normalisation with a learnt scale (initialised at 20, as ParseNet, ION and SSD) puts them on a comparable
footing before the concatenation, and the 1x1 conv brings 1024 channels back to the 512 the RPN and the
fc6 of the 2fc head expect (so fc6 can still start from ImageNet's classifier.0).

Resolution (``fusion_stride``). The paper says conv5_3 is "up-sampled to match" conv4_3 but calls conv4_3
14x14 at a 224 input, which is pool4's size (stride 16), the same as conv5_3's. Both are supported:

* 16 (default): conv4_3 is max-pooled 2x2 (the same op as pool4) to conv5_3's grid. This is what the
  paper's own numbers describe, and it keeps the RPN, the anchor sizes (128-512 px, designed for stride 16),
  the RoI pooling grid and the 2fc head's input exactly as in Faster R-CNN, so fusion costs only the norm,
  the pool and one 1x1 conv (~2% more FLOPs at 600x1000). Stride 8 would quadruple the RPN's positions and
  anchors (4x the 3x3 RPN conv, pre-NMS top-k over 4x the candidates) for anchors no smaller than 128 px.
* 8: conv5_3 is upsampled bilinearly (half-pixel centres, like torch's ``align_corners=False``) to conv4_3's
  grid (exact 2x when the input side is a multiple of 16).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from jaxdet import ops
from jaxdet.config import ModelConfig
from jaxdet.models.vgg import compute_dtype, max_pool_2x2


def l2_normalize(x: jax.Array, scale: jax.Array, eps: float = 1e-10) -> jax.Array:
    """x / ||x||_2 over the channel axis, times ``scale`` [C]; computed in float32. x [..., C]."""
    x32 = x.astype(jnp.float32)
    norm = jnp.sqrt(jnp.sum(x32 * x32, axis=-1, keepdims=True) + eps)
    return x32 / norm * scale.astype(jnp.float32)


def resize_bilinear(x: jax.Array, hw: tuple[int, int]) -> jax.Array:
    """Bilinear resize of NHWC ``x`` to spatial size ``hw`` with half-pixel centres and edge clamping
    (torch ``F.interpolate(mode="bilinear", align_corners=False)``); no antialiasing."""
    b, _, _, c = x.shape
    return jax.image.resize(x, (b, hw[0], hw[1], c), method="linear", antialias=False)


class L2NormScale(nnx.Module):
    def __init__(self, channels: int, init: float):
        self.scale = nnx.Param(jnp.full((channels,), init, jnp.float32))

    def __call__(self, x: jax.Array) -> jax.Array:
        return l2_normalize(x, self.scale[...])


class Fusion(nnx.Module):
    """conv4_3 + conv5_3 fusion. ``__call__(conv4_3 [B,H4,W4,C4], conv5_3 [B,H5,W5,C5])`` ->
    [B,Hf,Wf,fusion_channels*width] in the compute dtype, at stride ``cfg.fusion_stride``.

    Stride 16: conv4_3 is L2-normalised, then max-pooled 2x2 (floor) to H4//2 = H5. Normalising before
    pooling matches the ION/ParseNet order (normalise the layer's own output).
    Stride 8: conv5_3 is upsampled bilinearly to (H4, W4).
    """

    def __init__(self, c4: int, c5: int, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.stride = int(cfg.fusion_stride)
        self.norm4 = L2NormScale(c4, cfg.fusion_scale_init)
        self.out_channels = cfg.channels(cfg.fusion_channels)
        self.conv = nnx.Conv(c4 + c5, self.out_channels, (1, 1), dtype=compute_dtype(cfg),
                             param_dtype=jnp.float32, rngs=rngs)
        self.dtype = compute_dtype(cfg)
        self.impl = cfg.impl

    def __call__(self, conv4_3: jax.Array, conv5_3: jax.Array) -> jax.Array:
        a = self.norm4(conv4_3).astype(self.dtype)
        b = conv5_3.astype(self.dtype)
        if self.stride == 16:
            a = max_pool_2x2(a, self.impl)
            if a.shape[1:3] != b.shape[1:3]:
                raise ValueError(f"pooled conv4_3 {a.shape} and conv5_3 {b.shape} disagree")
        else:
            b = resize_bilinear(b, a.shape[1:3]).astype(self.dtype)
        return ops.relu(self.conv(jnp.concatenate([a, b], axis=-1)), grad_from=self.impl.relu_grad)
