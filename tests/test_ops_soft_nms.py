"""soft_nms / batched_soft_nms against a float64 NumPy soft-NMS written from seed eq. (8) and Bodla et al."""
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from jaxdet import ops

N, K = 40, 25


def iou64(a, b):
    iw = max(min(a[2], b[2]) - max(a[0], b[0]), 0.0)
    ih = max(min(a[3], b[3]) - max(a[1], b[1]), 0.0)
    inter = iw * ih
    union = max(a[2] - a[0], 0) * max(a[3] - a[1], 0) + max(b[2] - b[0], 0) * max(b[3] - b[1], 0) - inter
    return inter / union if union > 0 else 0.0


def ref_soft_nms(boxes, scores, method, t, sigma, thr, max_output, classes=None, valid=None):
    boxes = boxes.astype(np.float64)
    s = scores.astype(np.float64).copy()
    live = [i for i in range(len(s)) if not np.isnan(s[i]) and s[i] >= thr and (valid is None or valid[i])]
    out = []
    while live and len(out) < max_output:
        m = max(live, key=lambda i: (s[i], -i))
        out.append((m, s[m]))
        live.remove(m)
        for i in list(live):
            if classes is not None and classes[i] != classes[m]:
                continue
            o = iou64(boxes[m], boxes[i])
            if method == "linear":
                s[i] *= (1 - o) if o >= t else 1.0  # seed eq. (8)
            else:
                s[i] *= math.exp(-o * o / sigma)
            if s[i] < thr:
                live.remove(i)
    return out


@functools.lru_cache(maxsize=None)
def jitted(method, batched=False, max_output=K, unroll=4, impl="auto"):
    if batched:
        return jax.jit(lambda b, s, c, v: ops.batched_soft_nms(
            b, s, c, method=method, iou_threshold=0.3, sigma=0.5, score_threshold=0.05, max_output=max_output,
            valid=v, unroll=unroll, impl=impl))
    return jax.jit(lambda b, s, v: ops.soft_nms(b, s, method=method, iou_threshold=0.3, sigma=0.5,
                                                score_threshold=0.05, max_output=max_output, valid=v,
                                                unroll=unroll, impl=impl))


def rand_case(rng, n=N, scale=60.0):
    xy = rng.uniform(0, scale, size=(n, 2))
    wh = rng.uniform(5, scale / 2, size=(n, 2))
    return np.concatenate([xy, xy + wh], 1).astype(np.float32), rng.random(n).astype(np.float32)


def check(got, want, max_output=K):
    idx, sc, num = (np.asarray(x) for x in got)
    assert int(num) == len(want)
    assert list(idx[:len(want)]) == [i for i, _ in want]
    np.testing.assert_allclose(sc[:len(want)], [v for _, v in want], rtol=1e-5, atol=1e-6)
    assert np.all(idx[len(want):] == -1) and np.all(sc[len(want):] == 0)


@pytest.mark.parametrize("method", ["linear", "gaussian"])
def test_random_against_reference(method):
    rng = np.random.default_rng(73401)
    for _ in range(2):
        b, s = rand_case(rng)
        check(jitted(method)(b, s, np.ones(N, bool)), ref_soft_nms(b, s, method, 0.3, 0.5, 0.05, K))


@pytest.mark.parametrize("method", ["linear", "gaussian"])
def test_batched_against_reference(method):
    rng = np.random.default_rng(73402)
    b, s = rand_case(rng)
    c = rng.integers(0, 3, N).astype(np.int32)
    check(jitted(method, True)(b, s, c, np.ones(N, bool)),
          ref_soft_nms(b, s, method, 0.3, 0.5, 0.05, K, classes=c))


def test_unroll_does_not_change_results():
    rng = np.random.default_rng(73403)
    b, s = rand_case(rng)
    want = ref_soft_nms(b, s, "linear", 0.3, 0.5, 0.05, K)
    for u in (1, 3):
        check(jitted("linear", unroll=u)(b, s, np.ones(N, bool)), want)


def test_edge_cases():
    rng = np.random.default_rng(73404)
    f = jitted("linear")
    b, s = rand_case(rng)
    ones = np.ones(N, bool)
    # identical boxes: IoU 1 >= T zeroes the rest (linear); gaussian keeps decaying them
    bb = np.repeat(b[:1], N, 0)
    check(f(bb, s, ones), ref_soft_nms(bb, s, "linear", 0.3, 0.5, 0.05, K))
    check(jitted("gaussian")(bb, s, ones), ref_soft_nms(bb, s, "gaussian", 0.3, 0.5, 0.05, K))
    # equal scores: lower index first
    eq = np.full(N, 0.5, np.float32)
    check(f(b, eq, ones), ref_soft_nms(b, eq, "linear", 0.3, 0.5, 0.05, K))
    # NaN scores never selected; below-threshold scores dropped from the start
    sn = s.copy()
    sn[::4] = np.nan
    sn[1::4] = 0.01
    got = f(b, sn, ones)
    check(got, ref_soft_nms(b, sn, "linear", 0.3, 0.5, 0.05, K))
    assert not set(np.asarray(got[0]).tolist()) & set(range(0, N, 4)) - {-1}
    check(f(b, np.full(N, np.nan, np.float32), ones), [])
    check(f(b, s, np.zeros(N, bool)), [])
    v = np.arange(N) % 2 == 0
    check(f(b, s, v), ref_soft_nms(b, s, "linear", 0.3, 0.5, 0.05, K, valid=v))
    # zero-area / inverted boxes and boxes far outside the image
    bz = b.copy() - 500.0
    bz[:5, 2:] = bz[:5, :2]
    bz[5:8] = bz[5:8][:, [2, 3, 0, 1]]
    check(f(bz, s, ones), ref_soft_nms(bz, s, "linear", 0.3, 0.5, 0.05, K))
    # no boxes at all
    idx, sc, num = ops.soft_nms(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), max_output=4)
    assert np.all(np.asarray(idx) == -1) and np.all(np.asarray(sc) == 0) and int(num) == 0


def test_vmap_over_batch():
    rng = np.random.default_rng(73405)
    cases = [rand_case(rng) for _ in range(3)]
    fn = jax.jit(jax.vmap(lambda b, s: ops.soft_nms(b, s, method="gaussian", score_threshold=0.05,
                                                    max_output=K)))
    idx, sc, num = fn(jnp.stack([c[0] for c in cases]), jnp.stack([c[1] for c in cases]))
    for k, (b, s) in enumerate(cases):
        check((idx[k], sc[k], num[k]), ref_soft_nms(b, s, "gaussian", 0.3, 0.5, 0.05, K))


@pytest.mark.parametrize("method", ["linear", "gaussian"])
def test_pallas_kernel_against_reference(method):
    # The GPU default's kernel (impl="pallas"), here in Pallas interpret mode, against the float64 reference:
    # random boxes, class-aware, identical boxes (linear zeroes them: -inf * 0 must stay dead), equal scores,
    # NaN and invalid boxes, max_output above N (padding of both axes), and under vmap (the mapped axis becomes
    # the kernel's grid). It also equals the loop bitwise here.
    rng = np.random.default_rng(73406)
    ones = np.ones(N, bool)
    b, s = rand_case(rng)
    kern, loop = jitted(method, impl="pallas"), jitted(method, impl="loop")
    got = kern(b, s, ones)
    check(got, ref_soft_nms(b, s, method, 0.3, 0.5, 0.05, K))
    for x, y in zip(got, loop(b, s, ones)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    c = rng.integers(0, 3, N).astype(np.int32)
    check(jitted(method, True, impl="pallas")(b, s, c, ones), ref_soft_nms(b, s, method, 0.3, 0.5, 0.05, K,
                                                                        classes=c))
    bb = np.repeat(b[:1], N, 0)
    check(kern(bb, s, ones), ref_soft_nms(bb, s, method, 0.3, 0.5, 0.05, K))
    eq = np.full(N, 0.5, np.float32)
    check(kern(b, eq, ones), ref_soft_nms(b, eq, method, 0.3, 0.5, 0.05, K))
    sn = s.copy()
    sn[::4] = np.nan
    v = np.arange(N) % 3 != 0
    check(kern(b, sn, v), ref_soft_nms(b, sn, method, 0.3, 0.5, 0.05, K, valid=v))
    check(kern(b, s, np.zeros(N, bool)), [])
    many = N + 10
    check(jitted(method, max_output=many, impl="pallas")(b, s, ones),
          ref_soft_nms(b, s, method, 0.3, 0.5, 0.05, many), max_output=many)
    cases = [rand_case(rng) for _ in range(3)]
    fn = jax.jit(jax.vmap(lambda b, s: ops.soft_nms(b, s, method=method, score_threshold=0.05, max_output=K,
                                                    impl="pallas")))
    idx, sc, num = fn(jnp.stack([c[0] for c in cases]), jnp.stack([c[1] for c in cases]))
    for k, (bk, sk) in enumerate(cases):
        check((idx[k], sc[k], num[k]), ref_soft_nms(bk, sk, method, 0.3, 0.5, 0.05, K))


def test_auto_wiring_and_gpu_lowering():
    # "auto" is the loop here (CPU) and the Triton kernel when lowered for a GPU (no GPU needed): one kernel
    # launch for a vmapped batch of images, as the detector's post-processing calls it; "loop" never is.
    from jax import export

    rng = np.random.default_rng(73407)
    b, s = rand_case(rng)
    ones = np.ones(N, bool)
    for x, y in zip(jitted("linear")(b, s, ones), jitted("linear", impl="loop")(b, s, ones)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    unsafe = [export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]
    bb, ss, cc = jnp.zeros((8, 300, 4)), jnp.zeros((8, 300)), jnp.zeros((8, 300), jnp.int32)

    def lower(impl):
        f = jax.vmap(lambda b, s, c: ops.batched_soft_nms(b, s, c, max_output=100, impl=impl))
        return export.export(jax.jit(f), platforms=["cuda"], disabled_checks=unsafe)(bb, ss, cc).mlir_module()

    assert lower("auto").count("xla.gpu.triton") == 1
    assert "grid_x = 8" in lower("auto")
    assert "xla.gpu.triton" not in lower("loop")


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2 ** 31 - 1), st.sampled_from(["linear", "gaussian"]))
def test_property_never_raises_a_score(seed, method):
    rng = np.random.default_rng(seed)
    b, s = rand_case(rng)
    idx, sc, num = (np.asarray(x) for x in jitted(method)(b, s, np.ones(N, bool)))
    sel, got = idx[:int(num)], sc[:int(num)]
    assert len(set(sel.tolist())) == len(sel)
    assert np.all(got <= s[sel] + 1e-7)
    assert np.all(np.diff(got) <= 1e-7)  # each pick is the best current score, and scores only decay
    assert np.all(got >= 0.05)


def test_bad_inputs_raise():
    b = np.zeros((4, 4), np.float32)
    with pytest.raises(ValueError, match="scores"):
        ops.soft_nms(b, np.zeros(5), max_output=3)
    with pytest.raises(ValueError, match="boxes"):
        ops.soft_nms(np.zeros((4,)), np.zeros(4), max_output=3)
    with pytest.raises(ValueError, match="method"):
        ops.soft_nms(b, np.zeros(4), method="cubic", max_output=3)
    with pytest.raises(ValueError, match="max_output"):
        ops.soft_nms(b, np.zeros(4), max_output=2.5)
    with pytest.raises(ValueError, match="classes"):
        ops.batched_soft_nms(b, np.zeros(4), np.zeros(3, np.int32), max_output=3)
    with pytest.raises(ValueError, match="impl"):
        ops.soft_nms(b, np.zeros(4), max_output=3, impl="cuda")
    with pytest.raises(ValueError, match="warps"):
        ops.soft_nms(b, np.zeros(4), max_output=3, warps=0)


@pytest.mark.parametrize("impl", ["loop", "pallas"])
def test_linear_rescales_at_iou_exactly_threshold(impl):
    """Linear soft-NMS rescales at IoU >= T, inclusively (the seed's eq. (8)): a box at exactly IoU == T = 0.5
    of a selected box is rescaled by 1 - 0.5 (hard NMS, strict, keeps it untouched: test_ops_nms.py)."""
    from test_ops_nms import BOUNDARY_BOXES as b, BOUNDARY_SCORES as s

    assert iou64(b[0], b[1]) == 0.5 and iou64(b[2], b[3]) == 0.5
    want = ref_soft_nms(b, s, "linear", 0.5, 0.5, 0.001, len(s))
    got = {i: v for i, v in want}
    assert got[1] == s[1] * 0.5 and got[3] == s[3] * 0.5  # float64: rescaled on the boundary
    assert got[7] == s[7]  # below T: untouched
    run = functools.partial(ops.soft_nms, method="linear", iou_threshold=0.5, score_threshold=0.001,
                            max_output=len(s), impl=impl)
    check(jax.jit(run)(jnp.asarray(b), jnp.asarray(s)), want, len(s))
    check(jax.jit(functools.partial(ops.batched_soft_nms, method="linear", iou_threshold=0.5, score_threshold=0.001,
                                    max_output=len(s), impl=impl))(jnp.asarray(b), jnp.asarray(s),
                                                                   jnp.zeros(len(s), jnp.int32)), want, len(s))
