"""2x2 / stride-2 max pooling (VGG's pool1-pool4) with a fused, elementwise backward pass, alone
(:func:`max_pool_2x2`) or with the ReLU before it (:func:`relu_max_pool_2x2`).

The forward is torchvision's ``MaxPool2d(2, 2)`` (floor mode: an odd last row or column is dropped). The
gradient of ``lax.reduce_window``'s max is XLA's ``select_and_scatter``, a generic windowed scatter that is
slow on a GPU; for non-overlapping 2 x 2 windows the same gradient is a mask: each output's cotangent goes to
the first maximum of its window in row-major order ((0, 0), (0, 1), (1, 0), (1, 1)), i.e. the element
torch's ``max_pool2d`` backward (and ``select_and_scatter`` with XLA's ``>=`` select) picks, ties included.
The mask is elementwise work XLA fuses with its neighbours. Inputs with NaN in a window give that window no
gradient (a NaN compares unequal to every value).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxdet.ops.activations import relu


def _windows(x: jax.Array) -> jax.Array:
    """[B, H, W, C] -> [B, H // 2, 2, W // 2, 2, C] (floor mode: the odd last row / column dropped)."""
    b, h, w, c = x.shape
    h2, w2 = h // 2, w // 2
    return x[:, : 2 * h2, : 2 * w2].reshape(b, h2, 2, w2, 2, c)


def _unwindow(dwin: jax.Array, shape) -> jax.Array:
    """The inverse of :func:`_windows` for a gradient: [B, H // 2, 2, W // 2, 2, C] -> ``shape`` [B, H, W, C],
    zero in the odd last row / column that floor mode dropped."""
    b, h2, _, w2, _, c = dwin.shape
    dx = dwin.reshape(b, 2 * h2, 2 * w2, c)
    return jnp.pad(dx, ((0, 0), (0, shape[1] - 2 * h2), (0, shape[2] - 2 * w2), (0, 0)))


def _check(x, name):
    if x.ndim != 4 or x.shape[1] < 2 or x.shape[2] < 2:
        raise ValueError(f"{name} expects [B, H, W, C] with H, W >= 2, got shape {x.shape}")


POOL_BACKWARDS = ("slices", "reduce", "xla")
"""How :func:`max_pool_2x2`'s backward finds each window's first maximum (its ``backward`` argument; the
model's ``ModelConfig.impl.pool_bwd``). "slices" (default) compares every element with the window's max and
with the (at most three) window elements ranked before it, read as slices of the same [B, H/2, 2, W/2, 2, C]
view: one loop fusion over dx with no reduction. "reduce" takes the min rank of the maxima first, a reduction
over the two non-minor window axes that XLA's GPU emitter runs at a fraction of the bandwidth (H200: 0.59 +
0.52 ms for pool1 at batch 8 against ~0.15 ms of memory traffic). Both give the same gradient bit for bit.
"xla" is ``lax.reduce_window`` itself (``nnx.max_pool``), whose gradient is XLA's ``select_and_scatter``: the
same values and, for ties, the same first-maximum choice; kept for comparison."""

# position of each element in its 2 x 2 window, row-major: the first maximum is the lowest rank among the
# elements equal to the window's max
_RANK = np.array([[0, 1], [2, 3]], np.int8).reshape(1, 1, 2, 1, 2, 1)


def _pool(x):
    return jnp.max(_windows(x), axis=(2, 4))


def _bwd_slices(x, y, g):
    win, rank, gb = _windows(x), jnp.asarray(_RANK), g[:, :, None, :, None, :]
    eq = win == y[:, :, None, :, None, :]
    # an earlier maximum in the window (row-major) takes the gradient instead
    before = (((rank >= 1) & eq[:, :, :1, :, :1]) | ((rank >= 2) & eq[:, :, :1, :, 1:])
              | ((rank >= 3) & eq[:, :, 1:, :, :1]))
    return jnp.where(eq & ~before, gb, jnp.zeros((), g.dtype))


def _bwd_reduce(x, y, g):
    win, rank, gb = _windows(x), jnp.asarray(_RANK), g[:, :, None, :, None, :]
    first = jnp.min(jnp.where(win == y[:, :, None, :, None, :], rank, jnp.int8(4)), axis=(2, 4), keepdims=True)
    return jnp.where(rank == first, gb, jnp.zeros((), g.dtype))


@functools.lru_cache(maxsize=None)
def _pool_op(backward: str):
    """The custom-VJP pool whose backward is the ``backward`` form (one function per form, built once)."""
    dwin_fn = {"slices": _bwd_slices, "reduce": _bwd_reduce}[backward]

    @jax.custom_vjp
    def op(x):
        return _pool(x)

    def fwd(x):
        # the pooled output is kept beside the input: in a network it is the next layer's input, which that
        # layer keeps for its own backward anyway, and with it the backward reads x once
        y = _pool(x)
        return y, (x, y)

    def bwd(res, g):
        x, y = res
        return (_unwindow(dwin_fn(x, y, g), x.shape).astype(x.dtype),)

    op.defvjp(fwd, bwd)
    return op


def max_pool_2x2(x: jax.Array, *, backward: str = "slices") -> jax.Array:
    """2x2 max pool, stride 2, floor mode, NHWC: ``x [B, H, W, C] -> [B, H // 2, W // 2, C]``, any float
    dtype (kept). Gradient: to the first maximum of each window (torch's choice), computed by the static
    ``backward`` form (:data:`POOL_BACKWARDS`; the same gradient either way). Raises ValueError unless ``x``
    is 4-D with H, W >= 2, or for another ``backward``."""
    if backward not in POOL_BACKWARDS:
        raise ValueError(f"max_pool_2x2: backward must be one of {POOL_BACKWARDS}, got {backward!r}")
    _check(x, "max_pool_2x2")
    if backward == "xla":
        return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 2, 2, 1), (1, 2, 2, 1), "VALID")
    return _pool_op(backward)(x)


def _quarters(x: jax.Array) -> tuple[jax.Array, ...]:
    """A 2 x 2 window's four elements in row-major order, each [B, H // 2, W // 2, C] (floor mode)."""
    win = _windows(x)
    return win[:, :, 0, :, 0], win[:, :, 0, :, 1], win[:, :, 1, :, 0], win[:, :, 1, :, 1]


@jax.custom_vjp
def relu_max_pool_2x2(x: jax.Array) -> jax.Array:
    """``max_pool_2x2(relu(x))`` as one op: ``x [B, H, W, C]`` (a conv's pre-activation) ``-> [B, H // 2,
    W // 2, C]``, any float dtype (kept); floor mode, NHWC.

    The same values and the same gradient, bit for bit, as :func:`jaxdet.ops.relu` followed by
    :func:`max_pool_2x2` (ties and NaN included: each window's cotangent goes to the first maximum of its
    window in row-major order if that maximum is positive, else nowhere), with a cheaper backward: the
    separate ops keep the ReLU's output (a full-resolution array) and the backward reads it twice (the pool's
    comparisons, then the ReLU's mask); this op keeps one int8 per output (which window element takes the
    cotangent, 4 for none), so its backward reads a quarter-size byte array and the cotangent, and writes dx.
    ReLU and max commute (both monotone), so the differentiated forward pools first. Undifferentiated
    (inference) it is the separate ops themselves, so XLA sees what it sees without this op and fuses the ReLU
    into the convolution before it (H100, the detector's bf16 batch-8 inference: 10.18 ms with the
    pool-first form here, 9.79 with the separate ops). Raises ValueError unless ``x`` is 4-D with H, W >= 2."""
    _check(x, "relu_max_pool_2x2")
    return max_pool_2x2(relu(x))


def _relu_pool_fwd(x):
    _check(x, "relu_max_pool_2x2")
    q = _quarters(x)
    m = jnp.maximum(jnp.maximum(q[0], q[1]), jnp.maximum(q[2], q[3]))
    # the first element equal to the window's max (elementwise selects over the four quarters: one loop fusion
    # with the max, no reduction); a NaN window matches none of its elements, a max <= 0 passes no gradient
    first = jnp.full(m.shape, 4, jnp.int8)
    for k in (3, 2, 1, 0):
        first = jnp.where(q[k] == m, jnp.int8(k), first)
    first = jnp.where(m > 0, first, jnp.int8(4))
    return jnp.maximum(m, jnp.zeros((), x.dtype)), (first, x.shape)


def _relu_pool_bwd(res, g):
    first, shape = res
    rank = jnp.asarray(_RANK)
    dwin = jnp.where(rank == first[:, :, None, :, None, :], g[:, :, None, :, None, :], jnp.zeros((), g.dtype))
    return (_unwindow(dwin, shape),)


relu_max_pool_2x2.defvjp(_relu_pool_fwd, _relu_pool_bwd)
