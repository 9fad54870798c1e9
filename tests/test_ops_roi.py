"""roi_pool / roi_align against float64 NumPy transcriptions of torchvision's CPU kernels (NHWC here)."""
import functools
import math

import jax
import jax.test_util  # noqa: F401  (check_grads)
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdet import ops

N, H, W, C = 2, 7, 9, 3
PH, PW = 3, 2


def ref_bilinear(f, y, x):
    h, w = f.shape[:2]
    if y < -1.0 or y > h or x < -1.0 or x > w:
        return np.zeros(f.shape[2])
    y, x = max(y, 0.0), max(x, 0.0)
    yl, xl = int(y), int(x)
    if yl >= h - 1:
        yh = yl = h - 1
        y = float(yl)
    else:
        yh = yl + 1
    if xl >= w - 1:
        xh = xl = w - 1
        x = float(xl)
    else:
        xh = xl + 1
    ly, lx = y - yl, x - xl
    hy, hx = 1 - ly, 1 - lx
    return hy * hx * f[yl, xl] + hy * lx * f[yl, xh] + ly * hx * f[yh, xl] + ly * lx * f[yh, xh]


def ref_roi_align(feat, boxes, bidx, ph, pw, scale, g, aligned):
    feat = feat.astype(np.float64)
    out = np.zeros((len(boxes), ph, pw, feat.shape[3]))
    off = 0.5 if aligned else 0.0
    for r, (bx, n) in enumerate(zip(boxes.astype(np.float64), bidx)):
        x1, y1, x2, y2 = bx * scale - off
        rw, rh = x2 - x1, y2 - y1
        if not aligned:
            rw, rh = max(rw, 1.0), max(rh, 1.0)
        bh, bw = rh / ph, rw / pw
        for p in range(ph):
            for q in range(pw):
                acc = 0.0
                for iy in range(g):
                    y = y1 + p * bh + (iy + 0.5) * bh / g
                    for ix in range(g):
                        x = x1 + q * bw + (ix + 0.5) * bw / g
                        acc = acc + ref_bilinear(feat[n], y, x)
                out[r, p, q] = acc / (g * g)
    return out


def c_round(v):
    return math.floor(abs(v) + 0.5) * (1 if v >= 0 else -1)


def ref_pool_bins(boxes, bidx, ph, pw, h, w, scale):
    """torchvision's non-empty roi_pool bins: yields (r, n, p, q, hs, he, ws, we) cell ranges."""
    for r, (bx, n) in enumerate(zip(boxes.astype(np.float64), bidx)):
        xs, ys, xe, ye = (c_round(v * scale) for v in bx)
        rw, rh = max(xe - xs + 1, 1), max(ye - ys + 1, 1)
        # The kernel computes bin sizes and edges in T = float.
        bh, bw = np.float32(rh) / np.float32(ph), np.float32(rw) / np.float32(pw)
        for p in range(ph):
            hs = min(max(int(np.floor(np.float32(p) * bh)) + ys, 0), h)
            he = min(max(int(np.ceil(np.float32(p + 1) * bh)) + ys, 0), h)
            for q in range(pw):
                ws = min(max(int(np.floor(np.float32(q) * bw)) + xs, 0), w)
                we = min(max(int(np.ceil(np.float32(q + 1) * bw)) + xs, 0), w)
                if he > hs and we > ws:
                    yield r, n, p, q, hs, he, ws, we


def ref_roi_pool(feat, boxes, bidx, ph, pw, scale):
    feat = feat.astype(np.float64)
    _, h, w, c = feat.shape
    out = np.zeros((len(boxes), ph, pw, c))
    for r, n, p, q, hs, he, ws, we in ref_pool_bins(boxes, bidx, ph, pw, h, w, scale):
        out[r, p, q] = feat[n, hs:he, ws:we].reshape(-1, c).max(axis=0)
    return out


def make_boxes(rng, scale):
    """Random RoIs plus the edge cases: outside, partly outside, zero-area, inverted, whole map, tiny."""
    fh, fw = H / scale, W / scale
    xy = rng.uniform(-0.2, 0.9, (6, 2)) * [fw, fh]
    wh = rng.uniform(0.05, 0.8, (6, 2)) * [fw, fh]
    rand = np.concatenate([xy, xy + wh], 1)
    edge = np.array([[-3 * fw, -2 * fh, -fw, -fh], [-0.5 * fw, 0.3 * fh, 0.4 * fw, 1.6 * fh],
                     [0.3 * fw, 0.3 * fh, 0.3 * fw, 0.3 * fh], [0.8 * fw, 0.7 * fh, 0.2 * fw, 0.1 * fh],
                     [0, 0, fw, fh], [0.51 * fw, 0.49 * fh, 0.52 * fw, 0.5 * fh], [fw, fh, 2 * fw, 2 * fh]])
    boxes = np.concatenate([rand, edge]).astype(np.float32)
    return boxes, rng.integers(0, N, len(boxes)).astype(np.int32)


@functools.lru_cache(maxsize=None)
def align_fn(scale, g, aligned):
    return jax.jit(lambda f, b, i: ops.roi_align(f, b, i, (PH, PW), scale, g, aligned))


@functools.lru_cache(maxsize=None)
def pool_fn(scale):
    return jax.jit(lambda f, b, i: ops.roi_pool(f, b, i, (PH, PW), scale))


@pytest.mark.parametrize("scale,g,aligned", [(1.0, 2, False), (0.5, 2, True), (0.25, 1, False), (1.0, 3, True)])
def test_roi_align_reference(scale, g, aligned):
    rng = np.random.default_rng(76001)
    feat = rng.normal(size=(N, H, W, C)).astype(np.float32)
    boxes, bidx = make_boxes(rng, scale)
    got = align_fn(scale, g, aligned)(feat, boxes, bidx)
    assert got.shape == (len(boxes), PH, PW, C) and got.dtype == jnp.float32
    np.testing.assert_allclose(got, ref_roi_align(feat, boxes, bidx, PH, PW, scale, g, aligned), atol=2e-5)


@pytest.mark.parametrize("scale", [1.0, 0.5, 0.25])
def test_roi_pool_reference(scale):
    rng = np.random.default_rng(76002)
    feat = rng.normal(size=(N, H, W, C)).astype(np.float32)
    boxes, bidx = make_boxes(rng, scale)
    # Half-cell corners exercise round-half-away-from-zero.
    boxes[0] = np.array([0.5, 1.5, 2.5, 4.5], np.float32) / scale
    got = pool_fn(scale)(feat, boxes, bidx)
    np.testing.assert_allclose(got, ref_roi_pool(feat, boxes, bidx, PH, PW, scale), atol=1e-6)


def test_roi_pool_bin_edges_at_exact_multiples():
    # Ramps make each bin's max reveal its last (or first) column; widths 1..40 hit every p * L / 7 that is an
    # integer, where a reciprocal-multiply instead of a true division moves ceil() by one.
    w = 63
    ramp = np.arange(w, dtype=np.float32)
    feat = np.stack([np.broadcast_to(ramp, (4, w)), np.broadcast_to(-ramp, (4, w))], -1)[None]
    widths = np.arange(1, 41)
    boxes = np.stack([np.full(40, 20.0), np.zeros(40), 20.0 + widths - 1, np.full(40, 3.0)], 1).astype(np.float32)
    bidx = np.zeros(40, np.int32)
    got = jax.jit(lambda f, b, i: ops.roi_pool(f, b, i, (2, 7), 1.0))(feat, boxes, bidx)
    np.testing.assert_array_equal(got, ref_roi_pool(feat, boxes, bidx, 2, 7, 1.0))


def fd_grad(fn, feat, gout, eps):
    """Central differences of sum(gout * fn(feat)) for every feature entry, in float64.

    The ops act channel by channel, so all K = feat.size perturbed copies ride along the channel axis of
    one reference call: copy k sits in channels [k * C, (k + 1) * C).
    """
    n, h, w, c = feat.shape
    k = feat.size
    eye = np.eye(k).reshape(k, n, h, w, c).transpose(1, 2, 3, 0, 4) * eps  # [n, h, w, K, C]
    base = feat.astype(np.float64)[:, :, :, None, :]
    plus = fn((base + eye).reshape(n, h, w, k * c)).reshape(-1, k, c)
    minus = fn((base - eye).reshape(n, h, w, k * c)).reshape(-1, k, c)
    g = gout.reshape(-1, 1, c)
    return (np.sum(g * (plus - minus), axis=(0, 2)) / (2 * eps)).reshape(feat.shape)


def test_roi_align_gradient_matches_finite_differences():
    rng = np.random.default_rng(76003)
    feat = rng.normal(size=(N, H, W, C)).astype(np.float32)
    boxes, bidx = make_boxes(rng, 0.5)
    boxes, bidx = boxes[[0, 1, 2, 7, 10]], bidx[[0, 1, 2, 7, 10]]
    gout = rng.normal(size=(len(boxes), PH, PW, C))
    f = lambda x: jnp.sum(jnp.asarray(gout, jnp.float32) * ops.roi_align(x, boxes, bidx, (PH, PW), 0.5, 2, True))
    got = jax.jit(jax.grad(f))(feat)
    want = fd_grad(lambda x: ref_roi_align(x, boxes, bidx, PH, PW, 0.5, 2, True), feat, gout, 0.5)
    np.testing.assert_allclose(got, want, atol=1e-4)
    # and JAX's own central differences in float32 on random directions
    jax.test_util.check_grads(jax.jit(lambda x: ops.roi_align(x, boxes, bidx, (PH, PW), 0.5, 2, True)), (feat,),
                              order=1, modes=["rev"], eps=1e-2, atol=2e-2, rtol=2e-2)


def test_roi_pool_gradient_goes_to_argmax():
    rng = np.random.default_rng(76004)
    feat = rng.permutation(N * H * W * C).reshape(N, H, W, C).astype(np.float32) / 10  # no ties
    boxes, bidx = make_boxes(rng, 1.0)
    gout = rng.normal(size=(len(boxes), PH, PW, C))
    f = lambda x: jnp.sum(jnp.asarray(gout, jnp.float32) * ops.roi_pool(x, boxes, bidx, (PH, PW), 1.0))
    got = jax.jit(jax.grad(f))(feat)
    want = fd_grad(lambda x: ref_roi_pool(x, boxes, bidx, PH, PW, 1.0), feat, gout, 1e-3)
    np.testing.assert_allclose(got, want, atol=1e-4)


def test_roi_pool_ties_pick_first_in_row_major_order():
    feat = np.zeros((1, 4, 4, 1), np.float32)
    feat[0, 1, 3, 0] = feat[0, 2, 0, 0] = 5.0
    g = jax.jit(jax.grad(lambda x: jnp.sum(ops.roi_pool(x, np.array([[0, 0, 3, 3]], np.float32),
                                                 np.zeros(1, np.int32), 1, 1.0))))(feat)
    assert g[0, 1, 3, 0] == 1.0 and g.sum() == 1.0


def test_vmap_no_boxes_and_bf16():
    rng = np.random.default_rng(76005)
    feat = rng.normal(size=(3, 1, H, W, C)).astype(np.float32)
    boxes = np.stack([make_boxes(rng, 1.0)[0] for _ in range(3)])
    zeros = np.zeros(boxes.shape[:2], np.int32)
    got = jax.jit(jax.vmap(lambda f, b, i: ops.roi_align(f, b, i, (PH, PW), 1.0, 2, True)))(feat, boxes, zeros)
    pooled = jax.jit(jax.vmap(lambda f, b, i: ops.roi_pool(f, b, i, (PH, PW), 1.0)))(feat, boxes, zeros)
    for k in range(3):
        np.testing.assert_allclose(got[k], ref_roi_align(feat[k], boxes[k], zeros[k], PH, PW, 1.0, 2, True),
                                   atol=2e-5)
        np.testing.assert_allclose(pooled[k], ref_roi_pool(feat[k], boxes[k], zeros[k], PH, PW, 1.0), atol=1e-6)
    assert ops.roi_align(feat[0], np.zeros((0, 4), np.float32), np.zeros(0, np.int32), 2).shape == (0, 2, 2, C)
    assert ops.roi_pool(feat[0], np.zeros((0, 4), np.float32), np.zeros(0, np.int32), 2).shape == (0, 2, 2, C)
    half = align_fn(1.0, 2, True)(jnp.asarray(feat[0], jnp.bfloat16), boxes[0], zeros[0])
    assert half.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(half, np.float32), got[0], atol=5e-2)


def test_bad_inputs_raise():
    f = np.zeros((1, 4, 4, 2), np.float32)
    b = np.zeros((2, 4), np.float32)
    i = np.zeros(2, np.int32)
    for op in (ops.roi_pool, ops.roi_align):
        with pytest.raises(ValueError, match="NHWC"):
            op(f[0], b, i, 2)
        with pytest.raises(ValueError, match="boxes"):
            op(f, np.zeros((2, 5)), i, 2)
        with pytest.raises(ValueError, match="box_batch_index"):
            op(f, b, np.zeros(3, np.int32), 2)
        with pytest.raises(TypeError, match="box_batch_index"):
            op(f, b, np.zeros(2, np.float32), 2)
        with pytest.raises(ValueError, match="output_size"):
            op(f, b, i, (2, 0))
    with pytest.raises(ValueError, match="sampling_ratio"):
        ops.roi_align(f, b, i, 2, 1.0, 0)
    for op in (ops.roi_pool, ops.roi_align):
        with pytest.raises(ValueError, match="method"):
            op(f, b, i, 2, method="nope")
        with pytest.raises(ValueError, match="per image"):
            op(f, b, None, 2)  # [R, 4] boxes need a batch index
        with pytest.raises(ValueError, match="per image"):
            op(f, np.zeros((3, 2, 4), np.float32), None, 2)  # 3 images of boxes for a batch of 1


def test_roi_align_methods_and_per_image_form_agree():
    # Every method (gather forward / scatter or dense backward, dense with a one-hot over images, the
    # columns-first dense order) and the per-image [N, R, 4] form against the reference and each other.
    from jaxdet.ops import roi as roi_mod

    rng = np.random.default_rng(76006)
    feat = rng.normal(size=(N, H, W, C)).astype(np.float32)
    boxes, _ = make_boxes(rng, 0.5)
    per_image = np.stack([boxes, boxes[::-1]])  # [N, R, 4]
    flat, bidx = per_image.reshape(-1, 4), np.repeat(np.arange(N, dtype=np.int32), len(boxes))
    gout = rng.normal(size=(len(flat), PH, PW, C)).astype(np.float32)
    want = ref_roi_align(feat, flat, bidx, PH, PW, 0.5, 2, True)
    want_g = fd_grad(lambda x: ref_roi_align(x, flat, bidx, PH, PW, 0.5, 2, True), feat, gout, 0.5)

    def run(fn):
        y, vjp = jax.vjp(fn, jnp.asarray(feat))
        return y.reshape(want.shape), vjp(jnp.asarray(gout).reshape(y.shape))[0]

    cases = {m: jax.jit(lambda f, m=m: ops.roi_align(f, flat, bidx, (PH, PW), 0.5, 2, True, method=m))
             for m in ("gather", "dense", "gather_dense")}
    cases["per_image"] = jax.jit(lambda f: ops.roi_align(f, per_image, None, (PH, PW), 0.5, 2, True))
    z = jnp.zeros(len(boxes), jnp.int32)
    cases["dense_w_per_image"] = jax.jit(lambda f: jax.vmap(lambda fi, b: roi_mod._roi_align_flat(
        fi[None], b, z, PH, PW, jnp.float32(0.5), 2, True, "dense", order="w"))(f, jnp.asarray(per_image)))
    for name, fn in cases.items():
        y, g = run(fn)
        np.testing.assert_allclose(y, want, atol=2e-5, err_msg=name)
        np.testing.assert_allclose(g, want_g, atol=1e-4, err_msg=name)
    assert ops.roi_align(feat, per_image, None, 2).shape == (N, len(boxes), 2, 2, C)


def test_roi_pool_ties_gradient_and_per_image_form():
    # Values from a tiny set make many ties inside every bin; the gradient must go to the first maximum in
    # row-major order (torchvision's argmax), whichever of the table's 4 overlapping windows holds it.
    rng = np.random.default_rng(76007)
    feat = rng.integers(0, 3, size=(N, H, W, C)).astype(np.float32)
    boxes, bidx = make_boxes(rng, 1.0)
    gout = rng.normal(size=(len(boxes), PH, PW, C)).astype(np.float32)
    want_g = np.zeros((N, H, W, C))
    for r, n, p, q, hs, he, ws, we in ref_pool_bins(boxes, bidx, PH, PW, H, W, 1.0):
        for ch in range(C):
            win = feat[n, hs:he, ws:we, ch]
            i, j = np.unravel_index(np.argmax(win), win.shape)  # first max, row-major
            want_g[n, hs + i, ws + j, ch] += gout[r, p, q, ch]
    f = lambda x: jnp.sum(jnp.asarray(gout) * ops.roi_pool(x, boxes, bidx, (PH, PW), 1.0))
    np.testing.assert_allclose(jax.jit(jax.grad(f))(feat), want_g, atol=1e-5)
    # per-image form == flat form; the previous method (kept for benchmarks) still matches the reference
    per_image = np.stack([boxes, boxes[::-1]])
    got = jax.jit(lambda x: ops.roi_pool(x, per_image, None, (PH, PW), 1.0))(feat)
    flat, fb = per_image.reshape(-1, 4), np.repeat(np.arange(N, dtype=np.int32), len(boxes))
    np.testing.assert_allclose(got.reshape(-1, PH, PW, C), ref_roi_pool(feat, flat, fb, PH, PW, 1.0), atol=1e-6)
    old = jax.jit(lambda x: ops.roi_pool(x, boxes, bidx, (PH, PW), 1.0, method="table1d"))(feat)
    np.testing.assert_allclose(old, ref_roi_pool(feat, boxes, bidx, PH, PW, 1.0), atol=1e-6)


def ref_max_bin(extent, pooled):
    """Brute force: the longest bin (cells) over every RoI with integer corners in [0, extent] along one axis,
    by the reference's float32 edges (the map taken large enough that nothing is clipped)."""
    best = 0
    for s in range(extent + 1):
        for e in range(s, extent + 1):
            box = np.array([[s, s, e, e]], np.float32)
            for *_, hs, he, ws, we in ref_pool_bins(box, [0], pooled, 1, 10 * extent + 10, 10, 1.0):
                best = max(best, he - hs)
    return best


@pytest.mark.parametrize("extent,pooled", [(7, 3), (12, 7), (39, 7), (65, 7), (6, 2)])
def test_roi_pool_max_bin_bound(extent, pooled):
    got = ops.roi_pool_max_bin((extent, 3), (pooled, 2))
    assert got[0] == ref_max_bin(extent, pooled) and got[1] == ref_max_bin(3, 2)


@functools.lru_cache(maxsize=None)
def pool_capped_fn(method, max_bin, fallback, out=(PH, PW)):
    """jit of (features, boxes, bidx, gout) -> (pooled, feature gradient of sum(gout * pooled))."""
    from jaxdet.ops import roi as roi_mod

    def fn(f, b, i, g):
        y, vjp = jax.vjp(lambda x: roi_mod._roi_pool(x, b, i, out, 1.0, method=method, max_bin=max_bin,
                                                      fallback=fallback), f)
        return y, vjp(g)[0]
    return jax.jit(fn)


# max_bin (3, 5) on the 7 x 9 map: table2d keeps 2 x 3 levels (windows up to 2 rows x 4 cols), exact for bins up
# to 4 x 8 cells; rowexact keeps heights 1..3 exactly and widths up to 4 (exact up to 3 x 8).
CAP = (3, 5)
COVER = {"table2d": (4, 8), "rowexact": (3, 8)}


@pytest.mark.parametrize("method", ["table2d", "rowexact"])
def test_roi_pool_capped_exact_at_the_cap(method):
    # Random RoIs whose every bin fits what the capped table covers: the capped path alone (no fallback
    # test) is exact, values and gradient (ties included: small-integer values).
    rng = np.random.default_rng(76008)
    ch, cw = COVER[method]
    feat = rng.integers(0, 3, size=(N, H, W, C)).astype(np.float32)
    # RoI lengths up to PH * (cover - 1) rows keep every bin within the cover (bins <= ceil(L / P) + 1).
    lh = rng.integers(1, PH * (ch - 1) + 1, 40)
    lw = rng.integers(1, PW * (cw - 1) + 1, 40)
    y0, x0 = rng.integers(-2, H, 40), rng.integers(-2, W, 40)
    boxes = np.stack([x0, y0, x0 + lw - 1, y0 + lh - 1], 1).astype(np.float32)
    bidx = rng.integers(0, N, 40).astype(np.int32)
    spans = [(he - hs, we - ws) for *_, hs, he, ws, we in ref_pool_bins(boxes, bidx, PH, PW, H, W, 1.0)]
    assert max(s[0] for s in spans) <= ch and max(s[1] for s in spans) <= cw
    assert max(s[0] for s in spans) == ch or max(s[1] for s in spans) == cw  # some bin at the cover's edge
    gout = rng.normal(size=(len(boxes), PH, PW, C)).astype(np.float32)
    want_g = np.zeros((N, H, W, C))
    for r, n, p, q, hs, he, ws, we in ref_pool_bins(boxes, bidx, PH, PW, H, W, 1.0):
        for ch_ in range(C):
            win = feat[n, hs:he, ws:we, ch_]
            i, j = np.unravel_index(np.argmax(win), win.shape)
            want_g[n, hs + i, ws + j, ch_] += gout[r, p, q, ch_]
    # (the public call adds only the test that picks this path or the full table, both exact)
    y, g = pool_capped_fn(method, CAP, False)(feat, boxes, bidx, gout)
    np.testing.assert_array_equal(y, ref_roi_pool(feat, boxes, bidx, PH, PW, 1.0))
    np.testing.assert_allclose(g, want_g, atol=1e-5)


@pytest.mark.parametrize("method", ["table2d", "rowexact"])
def test_roi_pool_capped_longer_bins_fall_back(method):
    # One 1 x 1 bin per RoI, one cell longer than the capped table covers (rows, then columns), a spike in
    # the cell its windows miss; plus RoIs larger than the map. The capped path alone gets them wrong (so the
    # test can fail); the public call notices and answers from the full table, values and gradient.
    ch, cw = COVER[method]
    feat = -np.ones((1, H, W, 1), np.float32)
    spike_r, spike_c = (ch + 1) // 2 if method == "table2d" else ch, cw // 2
    feat[0, spike_r, 0, 0] = 5.0
    feat[0, 0, spike_c, 0] = 7.0
    boxes = np.array([[0, 0, 0, ch], [0, 0, cw, 0], [-20, -20, 40, 40]], np.float32)  # ch + 1 rows, cw + 1 cols
    bidx = np.zeros(3, np.int32)
    want = ref_roi_pool(feat, boxes, bidx, 1, 1, 1.0)
    assert want[:2].ravel().tolist() == [5.0, 7.0]
    ones = np.ones((3, 1, 1, 1), np.float32)
    unsafe, _ = pool_capped_fn(method, CAP, False, (1, 1))(feat, boxes, bidx, ones)
    assert np.all(np.asarray(unsafe)[:2].ravel() < 0)  # both spikes missed by the capped windows
    y, g = pool_capped_fn(method, CAP, True, (1, 1))(feat, boxes, bidx, ones)
    np.testing.assert_array_equal(y, want)
    g = np.asarray(g)
    assert g[0, 0, spike_c, 0] == 2.0 and g[0, spike_r, 0, 0] == 1.0 and g.sum() == 3.0
    # the issue-sized map: RoIs larger than the map with the detector's bound, against the reference
    rng = np.random.default_rng(76009)
    big = rng.normal(size=(1, 38, 64, 2)).astype(np.float32)
    rb = np.array([[-100, -50, 1500, 900], [0, 0, 1024, 608], [500, 200, 520, 230]], np.float32)
    got = jax.jit(lambda f, b: ops.roi_pool(f, b, np.zeros(3, np.int32), 7, 1 / 16, method=method,
                                            max_bin=ops.roi_pool_max_bin((39, 65), 7)))(big, rb)
    np.testing.assert_array_equal(got, ref_roi_pool(big, rb, np.zeros(3, np.int32), 7, 7, 1 / 16))


def test_roi_pool_max_bin_bad_values():
    f, b, i = np.zeros((1, 4, 4, 1), np.float32), np.zeros((1, 4), np.float32), np.zeros(1, np.int32)
    for bad in (0, (3,), (2, 0), 2.5, (True, 3)):
        with pytest.raises(ValueError, match="max_bin"):
            ops.roi_pool(f, b, i, 2, max_bin=bad)
    with pytest.raises(ValueError, match="rowexact"):
        ops.roi_pool(f, b, i, 2, method="rowexact")
    with pytest.raises(ValueError, match="extent_hw"):
        ops.roi_pool_max_bin((-1, 3), 7)


def test_roi_pool_direct_kernel_matches_reference():
    # The Pallas kernel of method="direct" ("auto" on a GPU), run here in interpret mode: values against the reference (3 channels:
    # padded to 4 inside), the gradient on ties to the first maximum in row-major order, per-image RoIs,
    # vmap, bfloat16 (a max is exact in any dtype) and RoIs past the map's edge (bins clipped or empty).
    rng = np.random.default_rng(76011)
    feat = rng.integers(0, 3, size=(N, H, W, C)).astype(np.float32)
    boxes, bidx = make_boxes(rng, 1.0)
    boxes[-1] = [W - 1.0, 2.0, W + 6.0, H + 5.0]                      # partly outside: empty bins give 0
    gout = rng.normal(size=(len(boxes), PH, PW, C)).astype(np.float32)
    direct = lambda x, b=boxes, i=bidx: ops.roi_pool(x, b, i, (PH, PW), 1.0, method="direct")  # noqa: E731
    np.testing.assert_array_equal(jax.jit(direct)(feat), ref_roi_pool(feat, boxes, bidx, PH, PW, 1.0))
    g = jax.jit(jax.grad(lambda x: jnp.sum(jnp.asarray(gout) * direct(x))))(feat)
    g_table = jax.jit(jax.grad(lambda x: jnp.sum(jnp.asarray(gout) * ops.roi_pool(
        x, boxes, bidx, (PH, PW), 1.0, method="table2d"))))(feat)
    np.testing.assert_array_equal(g, g_table)                          # table2d's tie rule is tested above
    per_image = np.stack([boxes, boxes[::-1]])
    got = jax.jit(lambda x: ops.roi_pool(x, per_image, None, (PH, PW), 1.0, method="direct"))(feat)
    flat, fb = per_image.reshape(-1, 4), np.repeat(np.arange(N, dtype=np.int32), len(boxes))
    np.testing.assert_array_equal(got.reshape(-1, PH, PW, C), ref_roi_pool(feat, flat, fb, PH, PW, 1.0))
    vm = jax.jit(jax.vmap(lambda f, b: ops.roi_pool(f[None], b, np.zeros(len(b), np.int32), (PH, PW), 1.0,
                                                    method="direct")))(feat, per_image)
    np.testing.assert_array_equal(vm, got)
    half = jax.jit(direct)(jnp.asarray(feat, jnp.bfloat16))
    assert half.dtype == jnp.bfloat16
    np.testing.assert_array_equal(np.asarray(half, np.float32), ref_roi_pool(feat, boxes, bidx, PH, PW, 1.0))


def test_roi_pool_auto_lowers_to_the_kernel_on_gpu_only():
    # Lowered for a GPU (no GPU needed; Pallas lowers the kernel to Triton here): method="auto"'s forward and
    # its gradient (argmax by the kernel, then the scatter) run the kernel, as does the default ("auto");
    # lowered for a CPU they take the table, as does method="table2d" lowered for a GPU.
    from jax import export

    unsafe = [export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]
    f = jnp.zeros((2, 38, 64, 96), jnp.bfloat16)     # 96 channels: padded to 128 for Triton
    b = jnp.zeros((2, 10, 4), jnp.float32)
    fwd = lambda f, b: ops.roi_pool(f, b, None, 7, 1 / 16, method="auto")  # noqa: E731
    grad = lambda f, b: jax.grad(lambda x: jnp.sum(fwd(x, b).astype(jnp.float32)))(f)  # noqa: E731
    lower = lambda fn, p, **kw: export.export(jax.jit(fn), platforms=[p], **kw)(f, b).mlir_module()  # noqa
    assert "xla.gpu.triton" in lower(fwd, "cuda", disabled_checks=unsafe)
    assert "xla.gpu.triton" in lower(grad, "cuda", disabled_checks=unsafe)
    assert "xla.gpu.triton" not in lower(fwd, "cpu")
    assert "xla.gpu.triton" in lower(lambda f, b: ops.roi_pool(f, b, None, 7, 1 / 16), "cuda",
                                     disabled_checks=unsafe)
    assert "xla.gpu.triton" not in lower(lambda f, b: ops.roi_pool(f, b, None, 7, 1 / 16, method="table2d"),
                                         "cuda")
