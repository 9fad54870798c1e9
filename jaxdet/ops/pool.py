"""2x2 / stride-2 max pooling (VGG's pool1-pool4) with a fused, elementwise backward pass.

The forward is torchvision's ``MaxPool2d(2, 2)`` (floor mode: an odd last row or column is dropped). The
gradient of ``lax.reduce_window``'s max is XLA's ``select_and_scatter``, a generic windowed scatter that is
slow on a GPU; for non-overlapping 2 x 2 windows the same gradient is a mask: each output's cotangent goes to
the first maximum of its window in row-major order ((0, 0), (0, 1), (1, 0), (1, 1)), i.e. the element
torch's ``max_pool2d`` backward (and ``select_and_scatter`` with XLA's ``>=`` select) picks, ties included.
The mask is elementwise work XLA fuses with its neighbours. Inputs with NaN in a window give that window no
gradient (a NaN compares unequal to every value).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _windows(x: jax.Array) -> jax.Array:
    """[B, H, W, C] -> [B, H // 2, 2, W // 2, 2, C] (floor mode: the odd last row / column dropped)."""
    b, h, w, c = x.shape
    h2, w2 = h // 2, w // 2
    return x[:, : 2 * h2, : 2 * w2].reshape(b, h2, 2, w2, 2, c)


@jax.custom_vjp
def max_pool_2x2(x: jax.Array) -> jax.Array:
    """2x2 max pool, stride 2, floor mode, NHWC: ``x [B, H, W, C] -> [B, H // 2, W // 2, C]``, any float
    dtype (kept). Gradient: to the first maximum of each window (torch's choice). Raises ValueError unless
    ``x`` is 4-D with H, W >= 2."""
    if x.ndim != 4 or x.shape[1] < 2 or x.shape[2] < 2:
        raise ValueError(f"max_pool_2x2 expects [B, H, W, C] with H, W >= 2, got shape {x.shape}")
    return jnp.max(_windows(x), axis=(2, 4))


def _fwd(x):
    # the pooled output is kept beside the input: in a network it is the next layer's input, which that layer
    # keeps for its own backward anyway, and with it the backward reads x once
    y = max_pool_2x2(x)
    return y, (x, y)


# position of each element in its 2 x 2 window, row-major: the first maximum is the lowest rank among the
# elements equal to the window's max
_RANK = np.array([[0, 1], [2, 3]], np.int8).reshape(1, 1, 2, 1, 2, 1)


# How the backward finds each window's first maximum: "slices" (default since session 20) compares every
# element with the window's max and with the (at most three) window elements ranked before it, read as slices
# of the same [B, H/2, 2, W/2, 2, C] view: one loop fusion over dx with no reduction. "reduce" (session 18)
# takes the min rank of the maxima first, a reduction over the two non-minor window axes that XLA's GPU
# emitter runs at a fraction of the bandwidth (session 19, H200: 0.59 + 0.52 ms for pool1 at batch 8 against
# ~0.15 ms of memory traffic). Both give the same gradient bit for bit; read at trace time. The slices form is
# not timed on a GPU yet (session 20 had no device time; bench_detector.py's row pool_bwd=reduce is the A/B).
BACKWARD = "slices"


def _bwd(res, g):
    x, y = res
    win = _windows(x)
    rank = jnp.asarray(_RANK)
    gb = g[:, :, None, :, None, :]
    if BACKWARD == "reduce":
        first = jnp.min(jnp.where(win == y[:, :, None, :, None, :], rank, jnp.int8(4)), axis=(2, 4),
                        keepdims=True)
        dwin = jnp.where(rank == first, gb, jnp.zeros((), g.dtype))
    elif BACKWARD == "slices":
        eq = win == y[:, :, None, :, None, :]
        # an earlier maximum in the window (row-major) takes the gradient instead
        before = (((rank >= 1) & eq[:, :, :1, :, :1]) | ((rank >= 2) & eq[:, :, :1, :, 1:])
                  | ((rank >= 3) & eq[:, :, 1:, :, :1]))
        dwin = jnp.where(eq & ~before, gb, jnp.zeros((), g.dtype))
    else:
        raise ValueError(f"jaxdet.ops.pool.BACKWARD must be 'slices' or 'reduce', got {BACKWARD!r}")
    b, h2, _, w2, _, c = dwin.shape
    dx = dwin.reshape(b, 2 * h2, 2 * w2, c)
    dx = jnp.pad(dx, ((0, 0), (0, x.shape[1] - 2 * h2), (0, x.shape[2] - 2 * w2), (0, 0)))
    return (dx.astype(x.dtype),)


max_pool_2x2.defvjp(_fwd, _bwd)
