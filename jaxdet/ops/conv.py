"""3x3 convolution + bias + ReLU for inputs with few channels (VGG's conv1_1 on RGB), as one Pallas kernel.

Why: conv1_1 reads 3 channels and writes 64, so it is bound by writing its output (8 x 608 x 1024 x 64 bfloat16
= 637 MB per batch of 8: ~0.19 ms at an H100's 3.35 TB/s), yet cuDNN runs it as an implicit GEMM with K = 27
padded for the tensor cores: 0.80 ms plus 0.07 ms of channel padding on an H200 (session 16's profile), 8% of
the detector's inference. Session 9 had timed the XLA rewrites (channels zero-padded to 4 / 8 / 16, an im2col
matrix product in HBM): none beat the direct convolution inside the detector. Each program here builds the
im2col patch of 128 output pixels ([128, 32] for RGB: K = 27 padded) in registers by one gather from the input's
channel planes (30 MB per batch, L2-resident), multiplies it by the [32, Cout] kernel on the tensor cores and
writes its output tile once. Timed on an H100 (session 19, BENCHMARKS.md): 0.29 ms against cuDNN's 0.85 for
conv1_1 at batch 8; the detector's inference 9.82 against 10.43 ms. The first form of session 18 ("rank1": 9 x
Cin rank-1 updates on the CUDA cores) ran 0.82-1.0 ms, no better than cuDNN, and stays as ``VARIANT = "rank1"``
for comparison; ``jaxdet.models.vgg.CONV_IMPL = "xla"`` takes the trunk back to nnx.Conv.

``conv3x3_relu(x, kernel, bias)``: ``y = relu(conv(x, kernel, stride 1, zero padding 1) + bias)``; NHWC
``x [B, H, W, Cin]``, HWIO ``kernel [3, 3, Cin, Cout]``, ``bias [Cout]``; the output has x's dtype. On an NVIDIA GPU the
kernel runs when :func:`conv3x3_kernel_applies` (Cin <= 4, Cout a power of two in 16..256, W a multiple of 32);
otherwise, and on other backends, ``lax.conv_general_dilated`` as flax's ``nnx.Conv`` calls it. The kernel's
products are exact (bfloat16 / float16 operands on the tensor cores; float32 ones by IEEE FMAs), its sums
float32, and it rounds once to x's dtype; XLA's float32 convolution on a GPU uses TF32 instead. The gradient
(custom VJP): the input's gradient by XLA's transposed convolution of the ReLU-masked cotangent (the trunk never
needs it: the images are not differentiated, so XLA drops it); the kernel and bias gradients, on an NVIDIA GPU
where the forward kernel runs, by one more Pallas kernel (:func:`_wgrad_pallas`, ``BACKWARD = "kernel"``, the
default), which masks the cotangent by the saved output in registers and multiplies each tile's transposed im2col
patch by it on the tensor cores, reading the cotangent and the saved output once and never writing the masked
cotangent. On session 21's H100 profile of the bf16 batch-8 train step, XLA's form (``BACKWARD = "xla"``, used on
every other backend) was a 0.68 ms mask-and-bias pass writing that 637 MB array plus cuDNN's 0.36 ms weight
gradient reading it back; the kernel's floor is its 1.27 GB of reads, ~0.4 ms. Session 23's H100 runs: 0.641 ms
alone against XLA's 1.183 (batch 8, bf16); the train step 25.83 ms with the kernel against 26.69 with XLA's form
(the mean of 58 steps; 0.34-0.97 ms apart over three runs).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from jaxdet.ops import activations

MAX_CIN = 4  # a thin input (RGB, RGB-D): K = 9 x Cin <= 36 fits one patch tile; wider inputs are cuDNN's case
VARIANT = "dot"  # "rank1": 9 x Cin rank-1 updates on the CUDA cores; "dot": im2col tile + tensor-core product
TILES = (128, 64, 32)  # output pixels per program along W, the first that divides W
WARPS = 4  # the best of 2 / 4 / 8 at tile 128 on an H100 (session 19's sweep: 0.29-0.30 ms for all)
_DIMS = ("NHWC", "HWIO", "NHWC")
# The kernel and bias gradients: "kernel" (jaxdet's Pallas weight-gradient kernel where the forward kernel runs;
# XLA elsewhere) or "xla" (the ReLU mask, then XLA's transposed convolution: cuDNN on a GPU). "kernel" since
# session 23's H100 run (experiments/detector/bench_detector.py --plan=final keeps "xla" as its A/B row). Read at trace time.
BACKWARD = "kernel"


def conv3x3_kernel_applies(x_shape, cout: int) -> bool:
    """Whether :func:`conv3x3_relu` can use the Pallas kernel for an input of ``x_shape`` ([B, H, W, Cin]) and
    ``cout`` output channels (where it can, it does so on an NVIDIA GPU)."""
    b, h, w, cin = x_shape
    return cin <= MAX_CIN and 16 <= cout <= 256 and cout & (cout - 1) == 0 and _tile(w) is not None and h >= 1


def _tile(w: int):
    return next((t for t in TILES if w % t == 0), None)


def _conv(x, kernel):
    return lax.conv_general_dilated(x, kernel, (1, 1), ((1, 1), (1, 1)), dimension_numbers=_DIMS)


def _conv_xla(x, kernel, bias, relu: bool):
    y = _conv(x, kernel) + bias.reshape(1, 1, 1, -1)
    return activations.relu(y) if relu else y  # the trunk's ReLU: its gradient from the output


def _conv_kernel(x_ref, w_ref, b_ref, o_ref, *, cin: int, tile: int, relu: bool):
    """"rank1" program (n, h, j): output row h of image n, columns [j * tile, (j + 1) * tile), all channels.
    ``x_ref [B, Cin, H + 2, W + 2]`` (channel planes, zero border), ``w_ref [9 * Cin, Cout]`` float32 (rows in
    (dy, dx, c) order), ``b_ref [Cout]`` float32, ``o_ref [B, H, W, Cout]``."""
    from jax.experimental import pallas as pl

    n, h, j = pl.program_id(0), pl.program_id(1), pl.program_id(2)
    w0 = j * tile
    acc = jnp.broadcast_to(b_ref[...][None, :], (tile, o_ref.shape[-1]))
    for dy in range(3):
        for dx in range(3):
            for c in range(cin):
                v = x_ref[n, c, h + dy, pl.ds(w0 + dx, tile)].astype(jnp.float32)
                acc = acc + v[:, None] * w_ref[(dy * 3 + dx) * cin + c, :][None, :]
    if relu:
        acc = jnp.maximum(acc, 0.0)
    o_ref[n, h, pl.ds(w0, tile), :] = acc.astype(o_ref.dtype)


def _conv_kernel_dot(x_ref, w_ref, b_ref, o_ref, *, cin: int, tile: int, relu: bool, hp: int, wp: int):
    """"dot" program (n, h, j), the same output tile as :func:`_conv_kernel`: one gather builds the tile's
    im2col patch [tile, KP] straight from the channel planes (``x_ref [B, Cin * (H + 2) * (W + 2)]``, flat),
    then one matrix product with ``w_ref [KP, Cout]`` (rows in (dy, dx, c) order, zero past 9 * Cin) on the
    tensor cores for bfloat16 / float16 (exact products, float32 sums), IEEE float32 FMAs for float32."""
    from jax.experimental import pallas as pl

    n, h, j = pl.program_id(0), pl.program_id(1), pl.program_id(2)
    kp = w_ref.shape[0]
    k = jnp.minimum(lax.broadcasted_iota(jnp.int32, (tile, kp), 1), 9 * cin - 1)  # padded rows: zero weights
    px = lax.broadcasted_iota(jnp.int32, (tile, kp), 0)
    dy, dx, c = k // (3 * cin), (k // cin) % 3, k % cin
    patch = x_ref[n, c * (hp * wp) + (h + dy) * wp + j * tile + px + dx]
    acc = jnp.dot(patch, w_ref[...], preferred_element_type=jnp.float32) + b_ref[...][None, :]
    if relu:
        acc = jnp.maximum(acc, 0.0)
    o_ref[n, h, pl.ds(j * tile, tile), :] = acc.astype(o_ref.dtype)


def _conv_pallas(x, kernel, bias, relu: bool, interpret: bool = False, *, variant: str | None = None,
                 tile: int | None = None, warps: int | None = None):
    """The kernel call; ``variant`` ("rank1" / "dot"), ``tile`` (must divide W) and ``warps`` default to the
    module's VARIANT, the first of TILES that divides W, and WARPS (experiments/detector/bench_detector.py sweeps them)."""
    from jax.experimental import pallas as pl

    b, h, w, cin = x.shape
    cout = kernel.shape[-1]
    variant = variant or VARIANT
    tile = tile or _tile(w)
    if w % tile:
        raise ValueError(f"tile {tile} does not divide W = {w}")
    # Channel planes with the zero border in place: every load of the kernel is in bounds and unmasked (the
    # same in interpret mode, which clamps out-of-range slices).
    xp = jnp.pad(jnp.transpose(x, (0, 3, 1, 2)), ((0, 0), (0, 0), (1, 1), (1, 1)))
    if variant == "rank1":
        body = functools.partial(_conv_kernel, cin=cin, tile=tile, relu=relu)
        wk = kernel.astype(jnp.float32).reshape(9 * cin, cout)
    elif variant == "dot":
        body = functools.partial(_conv_kernel_dot, cin=cin, tile=tile, relu=relu, hp=h + 2, wp=w + 2)
        kp = max(16, 1 << (9 * cin - 1).bit_length())  # the tensor cores' K: a power of two >= 16
        wk = jnp.pad(kernel.reshape(9 * cin, cout), ((0, kp - 9 * cin), (0, 0)))
        xp = xp.reshape(b, -1)
    else:
        raise ValueError(f"variant must be 'rank1' or 'dot', got {variant!r}")
    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu
        kw["compiler_params"] = plgpu.CompilerParams(num_warps=warps or WARPS, num_stages=1)
    return pl.pallas_call(body, out_shape=jax.ShapeDtypeStruct((b, h, w, cout), x.dtype),
                          grid=(b, h, w // tile), interpret=interpret, name="jaxdet_conv3x3",
                          **kw)(xp, wk, bias.astype(jnp.float32))


def _wgrad_kernel(x_ref, y_ref, g_ref, dk_ref, db_ref, *, cin: int, tile: int, relu: bool, hp: int, wp: int,
                  tiles: int):
    """Weight-gradient program (n, h): output row h of image n, all ``tiles`` column tiles of ``tile`` pixels
    in turn. Each tile's cotangent ``g [tile, Cout]`` is masked by the saved output (``y > 0``: the ReLU's
    gradient) in registers, and its transposed im2col patch ``[KP, tile]`` (gathered from the channel planes
    ``x_ref [B, Cin * (H + 2) * (W + 2)]`` as the forward's) times it adds to the row's kernel gradient
    ``[KP, Cout]`` (tensor cores for bfloat16 / float16, float32 sums); the masked cotangent's column sums
    add to its bias gradient. Writes the row's partial sums ``dk_ref [B, H, KP, Cout]``, ``db_ref [B, H,
    Cout]`` (float32), which XLA adds up."""
    from jax.experimental import pallas as pl

    n, h = pl.program_id(0), pl.program_id(1)
    kp, cout = dk_ref.shape[-2], dk_ref.shape[-1]
    k = jnp.minimum(lax.broadcasted_iota(jnp.int32, (kp, tile), 0), 9 * cin - 1)  # padded rows: dropped later
    px = lax.broadcasted_iota(jnp.int32, (kp, tile), 1)
    dy, dx, c = k // (3 * cin), (k // cin) % 3, k % cin
    base = c * (hp * wp) + (h + dy) * wp + px + dx

    def body(j, acc):
        ak, ab = acc
        gv = g_ref[n, h, pl.ds(j * tile, tile), :]
        if relu:
            gv = jnp.where(y_ref[n, h, pl.ds(j * tile, tile), :] > 0, gv, jnp.zeros_like(gv))
        patch = x_ref[n, base + j * tile]
        ak = ak + jnp.dot(patch, gv, preferred_element_type=jnp.float32)
        return ak, ab + jnp.sum(gv.astype(jnp.float32), axis=0)

    ak, ab = lax.fori_loop(0, tiles, body, (jnp.zeros((kp, cout), jnp.float32), jnp.zeros((cout,), jnp.float32)))
    dk_ref[n, h, :, :] = ak
    db_ref[n, h, :] = ab


def _wgrad_pallas(x, y, g, relu: bool, interpret: bool = False, *, tile: int | None = None,
                  warps: int | None = None):
    """(dkernel [3, 3, Cin, Cout], dbias [Cout]) of ``conv3x3_relu`` from its input ``x``, saved output ``y``
    and the cotangent ``g`` (both [B, H, W, Cout]), in x's dtype: the kernel of :func:`_wgrad_kernel` over a
    (B, H) grid, then the sum of its per-row partials (float32) by XLA."""
    from jax.experimental import pallas as pl

    b, h, w, cin = x.shape
    cout = g.shape[-1]
    tile = tile or _tile(w)
    if w % tile:
        raise ValueError(f"tile {tile} does not divide W = {w}")
    kp = max(16, 1 << (9 * cin - 1).bit_length())
    xp = jnp.pad(jnp.transpose(x, (0, 3, 1, 2)), ((0, 0), (0, 0), (1, 1), (1, 1))).reshape(b, -1)
    body = functools.partial(_wgrad_kernel, cin=cin, tile=tile, relu=relu, hp=h + 2, wp=w + 2, tiles=w // tile)
    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu
        kw["compiler_params"] = plgpu.CompilerParams(num_warps=warps or WARPS, num_stages=1)
    dk, db = pl.pallas_call(
        body, out_shape=(jax.ShapeDtypeStruct((b, h, kp, cout), jnp.float32),
                         jax.ShapeDtypeStruct((b, h, cout), jnp.float32)),
        grid=(b, h), interpret=interpret, name="jaxdet_conv3x3_wgrad", **kw)(xp, y, g.astype(x.dtype))
    dk = jnp.sum(dk, axis=(0, 1))[:9 * cin].reshape(3, 3, cin, cout)
    return dk.astype(x.dtype), jnp.sum(db, axis=(0, 1)).astype(x.dtype)


def _masked(y, g, relu: bool, dtype):
    """The cotangent of the convolution's output: ``g`` where the ReLU passed (``y > 0``), in ``dtype``."""
    return (jnp.where(y > 0, g, jnp.zeros_like(g)) if relu else g).astype(dtype)


def _wgrad_xla(x, y, g, relu: bool):
    """The same gradients as :func:`_wgrad_pallas` by the ReLU mask and XLA's transposed convolution."""
    gz = _masked(y, g, relu, x.dtype)
    (dk,) = jax.linear_transpose(lambda k: _conv(x, k), jnp.zeros((3, 3, x.shape[-1], g.shape[-1]), x.dtype))(gz)
    return dk.astype(x.dtype), jnp.sum(gz.astype(jnp.float32), axis=(0, 1, 2)).astype(x.dtype)


@functools.lru_cache(maxsize=None)
def _fused(relu: bool, impl: str):
    """The custom-VJP op for one (relu, impl): impl "auto" (kernel on CUDA, XLA elsewhere) or "interpret"
    (the kernel in Pallas interpret mode on any backend: tests)."""
    def forward(x, kernel, bias):
        kern = lambda a, k, c: _conv_pallas(a, k, c, relu)  # noqa: E731
        if impl == "interpret":
            return _conv_pallas(x, kernel, bias, relu, interpret=True)
        return lax.platform_dependent(x, kernel, bias, cuda=kern,
                                      default=lambda a, k, c: _conv_xla(a, k, c, relu))

    @jax.custom_vjp
    def op(x, kernel, bias):
        return forward(x, kernel, bias)

    def fwd(x, kernel, bias):
        y = forward(x, kernel, bias)
        return y, (x, kernel, y)

    def bwd(res, g):
        x, kernel, y = res
        if BACKWARD not in ("xla", "kernel"):
            raise ValueError(f"jaxdet.ops.conv.BACKWARD must be 'xla' or 'kernel', got {BACKWARD!r}")
        (dx,) = jax.linear_transpose(lambda a: _conv(a, kernel), x)(_masked(y, g, relu, x.dtype))
        if BACKWARD == "xla":
            dk, db = _wgrad_xla(x, y, g, relu)
        elif impl == "interpret":
            dk, db = _wgrad_pallas(x, y, g, relu, interpret=True)
        else:
            dk, db = lax.platform_dependent(x, y, g, cuda=lambda a, o, c: _wgrad_pallas(a, o, c, relu),
                                            default=lambda a, o, c: _wgrad_xla(a, o, c, relu))
        return dx.astype(x.dtype), dk.astype(kernel.dtype), db.astype(x.dtype)

    op.defvjp(fwd, bwd)
    return op


def conv3x3_relu(x: jax.Array, kernel: jax.Array, bias: jax.Array, *, relu: bool = True,
                 impl: str = "auto") -> jax.Array:
    """``relu(conv3x3(x, kernel) + bias)`` (``relu=False``: without the ReLU), stride 1, zero padding 1.

    x [B, H, W, Cin] float (NHWC), kernel [3, 3, Cin, Cout] (HWIO), bias [Cout]; x, kernel and bias share one
    dtype (cast them first, as ``nnx.Conv(dtype=...)`` does). Returns [B, H, W, Cout] in that dtype.
    ``impl``: "auto" (the Pallas kernel on an NVIDIA GPU where :func:`conv3x3_kernel_applies`, else XLA's
    convolution), "xla", or "interpret" (the kernel in Pallas interpret mode on any backend: slow, for tests).
    Raises ValueError on other shapes or mixed dtypes.
    """
    if x.ndim != 4 or kernel.shape[:3] != (3, 3, x.shape[-1]) or bias.shape != kernel.shape[-1:]:
        raise ValueError(f"conv3x3_relu expects x [B,H,W,Cin], kernel [3,3,Cin,Cout], bias [Cout]; got "
                         f"{x.shape}, {kernel.shape}, {bias.shape}")
    if not (x.dtype == kernel.dtype == bias.dtype) or not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"conv3x3_relu expects one float dtype, got {x.dtype}, {kernel.dtype}, {bias.dtype}")
    if impl not in ("auto", "xla", "interpret"):
        raise ValueError(f"impl must be 'auto', 'xla' or 'interpret', got {impl!r}")
    applies = conv3x3_kernel_applies(x.shape, kernel.shape[-1])
    if impl == "interpret" and not applies:
        raise ValueError(f"the conv3x3 kernel does not apply to x {x.shape} -> {kernel.shape[-1]} channels "
                         f"(Cin <= {MAX_CIN}, Cout a power of two in 16..256, W a multiple of {TILES[-1]})")
    if impl == "xla" or not applies:
        return _conv_xla(x, kernel, bias, relu)
    return _fused(relu, impl)(x, kernel, bias)
