"""conv4_3 + conv5_3 fusion: L2 normalisation, bilinear upsampling and the whole block against float64 NumPy."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jaxdet.config import ModelConfig
from jaxdet.models.fusion import Fusion, l2_normalize, resize_bilinear


def np_l2norm(x, scale):
    x = x.astype(np.float64)
    return x / np.sqrt((x * x).sum(-1, keepdims=True) + 1e-10) * scale


def np_bilinear(x, oh, ow):
    """torch F.interpolate(mode='bilinear', align_corners=False) from its definition, NHWC, float64."""
    n, h, w, c = x.shape
    x = x.astype(np.float64)

    def coords(out, inp):
        src = (np.arange(out) + 0.5) * (inp / out) - 0.5
        src = np.maximum(src, 0.0)
        i0 = np.minimum(np.floor(src).astype(int), inp - 1)
        i1 = np.minimum(i0 + 1, inp - 1)
        lam = src - i0
        return i0, i1, lam

    y0, y1, ly = coords(oh, h)
    x0, x1, lx = coords(ow, w)
    top = x[:, y0][:, :, x0] * (1 - lx)[None, None, :, None] + x[:, y0][:, :, x1] * lx[None, None, :, None]
    bot = x[:, y1][:, :, x0] * (1 - lx)[None, None, :, None] + x[:, y1][:, :, x1] * lx[None, None, :, None]
    return top * (1 - ly)[None, :, None, None] + bot * ly[None, :, None, None]


def np_maxpool2(x):
    n, h, w, c = x.shape
    h2, w2 = h // 2, w // 2
    return x[:, :2 * h2, :2 * w2].reshape(n, h2, 2, w2, 2, c).max(axis=(2, 4))


def test_l2_normalize_matches_numpy():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 5, 7, 16)).astype(np.float32) * 30
    scale = rng.uniform(1, 30, size=16).astype(np.float32)
    got = np.asarray(l2_normalize(jnp.asarray(x), jnp.asarray(scale)))
    np.testing.assert_allclose(got, np_l2norm(x, scale), rtol=1e-5, atol=1e-6)
    # unit norm per position times the scale when the scale is constant
    got1 = np.asarray(l2_normalize(jnp.asarray(x), jnp.ones(16)))
    np.testing.assert_allclose(np.linalg.norm(got1, axis=-1), 1.0, rtol=1e-5)


@pytest.mark.parametrize("src,dst", [((4, 6), (8, 12)), ((37, 62), (75, 125)), ((5, 3), (11, 7))])
def test_bilinear_upsampling_matches_torch_definition(src, dst):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(2, *src, 3)).astype(np.float32)
    got = np.asarray(resize_bilinear(jnp.asarray(x), dst))
    np.testing.assert_allclose(got, np_bilinear(x, *dst), rtol=1e-5, atol=5e-5)  # float32 weights


def test_bilinear_matches_torch_interpolate():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(2)
    x = rng.normal(size=(1, 9, 14, 4)).astype(np.float32)
    ref = torch.nn.functional.interpolate(torch.from_numpy(x).permute(0, 3, 1, 2), size=(19, 27),
                                          mode="bilinear", align_corners=False).permute(0, 2, 3, 1).numpy()
    np.testing.assert_allclose(np.asarray(resize_bilinear(jnp.asarray(x), (19, 27))), ref, atol=1e-5)


def _fusion_reference(f, c4, c5, stride):
    a = np_l2norm(c4, np.asarray(f.norm4.scale[...], np.float64))
    if stride == 16:
        a = np_maxpool2(a)
        b = c5.astype(np.float64)
    else:
        b = np_bilinear(c5, c4.shape[1], c4.shape[2])
    cat = np.concatenate([a, b], -1)
    k = np.asarray(f.conv.kernel[...], np.float64)[0, 0]
    return np.maximum(cat @ k + np.asarray(f.conv.bias[...], np.float64), 0.0)


@pytest.mark.parametrize("stride", [16, 8])
def test_fusion_block_matches_numpy(stride):
    cfg = ModelConfig(width=1 / 16, fusion_stride=stride)
    c = cfg.channels(512)
    f = Fusion(c, c, cfg, rngs=nnx.Rngs(3))
    assert f.out_channels == c
    np.testing.assert_array_equal(np.asarray(f.norm4.scale[...]), 20.0)  # ParseNet / ION init
    f.conv.bias[...] = jnp.asarray(np.random.default_rng(4).normal(size=c).astype(np.float32) * 0.1)
    rng = np.random.default_rng(5)
    c4 = np.abs(rng.normal(size=(2, 10, 14, c))).astype(np.float32) * 50  # conv4_3: large ReLU activations
    c5 = np.abs(rng.normal(size=(2, 5, 7, c))).astype(np.float32)
    got = np.asarray(jax.jit(lambda a, b: f(a, b))(jnp.asarray(c4), jnp.asarray(c5)))
    want = _fusion_reference(f, c4, c5, stride)
    assert got.shape == ((2, 5, 7, c) if stride == 16 else (2, 10, 14, c))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_fusion_scale_is_learnable():
    cfg = ModelConfig(width=1 / 16)
    c = cfg.channels(512)
    f = Fusion(c, c, cfg, rngs=nnx.Rngs(0))
    rng = np.random.default_rng(6)
    c4 = jnp.asarray(np.abs(rng.normal(size=(1, 4, 4, c))).astype(np.float32))
    c5 = jnp.asarray(np.abs(rng.normal(size=(1, 2, 2, c))).astype(np.float32))
    grads = nnx.grad(lambda m: jnp.sum(m(c4, c5)))(f)
    g = np.asarray(grads.norm4.scale[...])
    assert g.shape == (c,) and np.any(g != 0)


def test_fusion_bfloat16_compute_float32_params():
    cfg = ModelConfig(width=1 / 16, dtype="bfloat16")
    c = cfg.channels(512)
    f = Fusion(c, c, cfg, rngs=nnx.Rngs(0))
    assert f.conv.kernel[...].dtype == jnp.float32 and f.norm4.scale[...].dtype == jnp.float32
    out = f(jnp.ones((1, 4, 4, c)), jnp.ones((1, 2, 2, c)))
    assert out.dtype == jnp.bfloat16
