"""VGG16 trunk (Simonyan & Zisserman 2015) in flax.nnx, laid out like torchvision's ``vgg16().features``.

The 13 3x3 convolutions keep torchvision's order and names (conv1_1 ... conv5_3 = ``features.0`` ...
``features.28``) so ImageNet weights map 1:1 (jaxdet.weights). Pools: 2x2 max, stride 2, floor mode, after
conv1_2, conv2_2, conv3_3 (pool1-3) and conv4_3 (pool4); pool5 is not applied: Faster R-CNN reads conv5_3
at stride 16. Parameter count at width 1, no norm: 14,714,688 (torchvision's ``features``).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from jaxdet import ops
from jaxdet.config import VGG16_LAYERS, ImplConfig, ModelConfig

_CHANNELS = {1: 64, 2: 128, 3: 256, 4: 512, 5: 512}


def compute_dtype(cfg: ModelConfig):
    return jnp.bfloat16 if cfg.dtype == "bfloat16" else jnp.float32


def max_pool_2x2(x: jax.Array, impl: ImplConfig = ImplConfig()) -> jax.Array:
    """2x2 max pool, stride 2, floor mode (torchvision's MaxPool2d(2, 2)); NHWC. :func:`jaxdet.ops.max_pool_2x2`:
    its backward is an elementwise mask instead of XLA's select_and_scatter, in the form ``impl.pool_bwd``."""
    return ops.max_pool_2x2(x, backward=impl.pool_bwd)


def _groups(channels: int, want: int) -> int:
    return math.gcd(channels, want)


class ConvBlock(nnx.Module):
    """3x3 conv (pad 1) -> optional BatchNorm/GroupNorm -> ReLU, run as ``cfg.impl`` says (conv1*, relu_grad)."""

    def __init__(self, cin: int, cout: int, cfg: ModelConfig, *, rngs: nnx.Rngs):
        dt = compute_dtype(cfg)
        # He init as torchvision's VGG (kaiming_normal_, fan_out); matters only when training from scratch.
        self.conv = nnx.Conv(cin, cout, (3, 3), padding=((1, 1), (1, 1)), dtype=dt, param_dtype=jnp.float32,
                             kernel_init=nnx.initializers.variance_scaling(2.0, "fan_out", "normal"),
                             rngs=rngs)
        if cfg.norm == "batch":
            # torch's momentum 0.1 is flax's 0.9; statistics in float32.
            self.norm = nnx.BatchNorm(cout, momentum=0.9, epsilon=1e-5, dtype=jnp.float32, rngs=rngs)
        elif cfg.norm == "group":
            self.norm = nnx.GroupNorm(cout, num_groups=_groups(cout, cfg.group_norm_groups), epsilon=1e-5,
                                      dtype=jnp.float32, rngs=rngs)
        else:
            self.norm = None
        self.dtype = dt
        self.impl = cfg.impl

    def _uses_kernel(self, x_shape) -> bool:
        """Whether this layer runs as jaxdet.ops.conv3x3_relu (conv + bias + ReLU in one op) for this input."""
        impl = self.impl
        return (self.norm is None and impl.conv1 == "auto"
                and ops.conv3x3_kernel_applies(x_shape, self.conv.out_features, impl.conv1_tile or None))

    def fuses_relu(self, x_shape) -> bool:
        """Whether ``__call__(x, relu=False)`` can return the pre-activation (not for the fused conv kernel,
        whose ReLU is inside it)."""
        return not self._uses_kernel(x_shape)

    def __call__(self, x: jax.Array, relu: bool = True) -> jax.Array:
        """``relu=False``: the pre-activation (for a ReLU fused into the op after it; see fuses_relu)."""
        if self._uses_kernel(x.shape):
            # thin input (conv1_1 on RGB): the fused kernel (jaxdet.ops.conv: cuDNN takes ~6x the time writing
            # its output needs); the same numbers as nnx.Conv's path below up to float32 rounding
            dt = self.dtype
            kernel, bias = self.conv.kernel[...].astype(dt), self.conv.bias[...].astype(dt)
            im = self.impl
            return ops.conv3x3_relu(x.astype(dt), kernel, bias, variant=im.conv1_variant, backward=im.conv1_bwd,
                                    tile=im.conv1_tile or None, warps=im.conv1_warps, grad_from=im.relu_grad)
        y = self.conv(x)
        if self.norm is not None:
            y = self.norm(y).astype(self.dtype)
        return ops.relu(y, grad_from=self.impl.relu_grad) if relu else y


class VGG16(nnx.Module):
    """VGG16 trunk. ``stages``: how many of the 5 stages to build (4 for conv4_3-only detectors).

    ``__call__(images [B,H,W,3] float, normalized) -> dict``: every built layer's output by name
    (``"conv1_1"`` ... ``"conv5_3"``, NHWC, compute dtype), with ``"conv4_3"`` / ``"conv5_3"`` always naming
    the last conv of stage 4 / 5 (even when that conv was dropped, see ModelConfig.drop_convs), plus
    ``"pool4"`` (stride 16). Strides: stage s is at 2**(s-1) (floor division for odd sizes).
    ``cfg.frozen_stages = k`` (None: 0): every conv output of stages <= k is a constant for differentiation (at
    k = 5 the whole trunk is), so no gradient reaches their parameters. ``cfg.impl.relu_pool``: "fused" runs
    each stage's last ReLU and its pool as :func:`jaxdet.ops.relu_max_pool_2x2` on the conv's pre-activation
    (its backward keeps one int8 per pooled output, not the full-resolution ReLU output), "separate" as ReLU
    then pool (the same values and gradients bit for bit; inference compiles the same either way).
    Raises ValueError if images are not rank-4 with 3 channels.
    """

    def __init__(self, cfg: ModelConfig, *, stages: int = 5, rngs: nnx.Rngs):
        self.stages = stages
        self.frozen_stages = int(cfg.frozen_stages or 0)
        self.layer_names = tuple(n for n in VGG16_LAYERS if int(n[4]) <= stages and n not in cfg.drop_convs)
        cin = 3
        self.layers = nnx.Dict()
        for name in self.layer_names:
            cout = cfg.channels(_CHANNELS[int(name[4])])
            self.layers[name] = ConvBlock(cin, cout, cfg, rngs=rngs)
            cin = cout
        self.out_channels = cin
        self.dtype = compute_dtype(cfg)
        self.impl = cfg.impl

    def __call__(self, images: jax.Array, *, upto: str | None = None) -> dict[str, jax.Array]:
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"VGG16 expects images [B,H,W,3] NHWC, got shape {images.shape}")
        impl = self.impl
        x = images.astype(self.dtype)
        out: dict[str, jax.Array] = {}
        stage = 1
        pre = None  # the last conv's pre-activation when its ReLU is left to the pool after it (relu_pool)
        names = self.layer_names
        for i, name in enumerate(names):
            s = int(name[4])
            while stage < s:  # pool between stages
                if stage >= 3:
                    out[f"conv{stage}_3"] = x
                x = max_pool_2x2(x, impl) if pre is None else ops.relu_max_pool_2x2(pre)
                pre = None
                out[f"pool{stage}"] = x
                stage += 1
            layer = self.layers[name]
            pool_next = i + 1 < len(names) and int(names[i + 1][4]) > s and upto != name
            if impl.relu_pool == "fused" and pool_next and layer.fuses_relu(x.shape):
                pre = layer(x, relu=False)
                if s <= self.frozen_stages:
                    pre = jax.lax.stop_gradient(pre)
                # the ReLU output itself, for the dict (conv4_3 feeds the fusion; the others are unused, and
                # XLA drops what nothing reads)
                x = ops.relu(pre, grad_from=impl.relu_grad)
            else:
                x = layer(x)
            if s <= self.frozen_stages:
                # A constant for differentiation: the backward pass of the frozen stages (convs and pools) is
                # never computed, rather than computed and discarded.
                x = jax.lax.stop_gradient(x)
            out[name] = x
            if upto is not None and name == upto:
                return out
        out[f"conv{stage}_3"] = x
        if stage == 4:
            out["pool4"] = max_pool_2x2(x, impl)
        return out


def vgg16_param_count(width: float = 1.0, stages: int = 5, drop: tuple[str, ...] = ()) -> int:
    """Arithmetic parameter count of the trunk without norm layers (14,714,688 at width 1)."""
    cfg = ModelConfig(width=width)
    total, cin = 0, 3
    for name in VGG16_LAYERS:
        if int(name[4]) > stages or name in drop:
            continue
        cout = cfg.channels(_CHANNELS[int(name[4])])
        total += 9 * cin * cout + cout
        cin = cout
    return total
