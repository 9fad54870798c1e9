"""jaxdet.ops.relu against the published definition (max(x, 0), derivative 1 for x > 0 and 0 otherwise) in
float64 NumPy, and the property it exists for: its backward keeps the output, not the input."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxdet import ops
from jaxdet.ops import activations


def _ref(x):
    x = np.asarray(x, np.float64)
    return np.maximum(x, 0.0), (x > 0).astype(np.float64)


_value_and_grad = jax.jit(jax.value_and_grad(lambda a, w: jnp.sum(ops.relu(a) * w)))


@settings(max_examples=25, deadline=None)
# one shape (one compile); no subnormals: XLA flushes them to zero, so they get jax.nn.relu's gradient 0 too
@given(st.lists(st.floats(-1e3, 1e3, allow_nan=False, allow_subnormal=False, width=32), min_size=40, max_size=40))
def test_value_and_gradient_match_float64_definition(vals):
    x = np.asarray(vals, np.float32)
    w = np.linspace(-2.0, 3.0, x.size).astype(np.float32)  # a non-uniform cotangent
    y, dx = _value_and_grad(x, w)
    ry, rmask = _ref(x)
    assert float(y) == pytest.approx(float(np.sum(ry * w)), rel=1e-5, abs=1e-4)
    np.testing.assert_array_equal(np.asarray(dx), (rmask * w).astype(np.float32))


def test_edge_cases_zero_negative_zero_nan_inf():
    x = jnp.array([0.0, -0.0, -1.0, 2.5, jnp.nan, jnp.inf, -jnp.inf], jnp.float32)
    y = np.asarray(ops.relu(x))
    np.testing.assert_array_equal(y[[0, 1, 2, 3, 5, 6]], [0.0, 0.0, 0.0, 2.5, np.inf, 0.0])
    assert np.isnan(y[4])
    g = jax.grad(lambda a: jnp.sum(ops.relu(a)))(x)
    # derivative at 0 is 0 (jax.nn.relu's and torch's choice); NaN gets no gradient
    np.testing.assert_array_equal(np.asarray(g), [0, 0, 0, 1, 0, 1, 0])
    np.testing.assert_array_equal(np.asarray(g), np.asarray(jax.grad(lambda a: jnp.sum(jax.nn.relu(a)))(x)))
    tiny = jnp.array([1e-45, 1e-39], jnp.float32)  # float32 subnormals: flushed to zero by XLA, as for jax.nn.relu
    np.testing.assert_array_equal(np.asarray(jax.jit(jax.grad(lambda a: jnp.sum(ops.relu(a))))(tiny)),
                                  np.asarray(jax.jit(jax.grad(lambda a: jnp.sum(jax.nn.relu(a))))(tiny)))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16, jnp.float16])
def test_dtype_kept_and_vmap_matches_loop(dtype):
    x = jax.random.normal(jax.random.key(5), (3, 5, 4)).astype(dtype)
    f = jax.grad(lambda a: jnp.sum(ops.relu(a).astype(jnp.float32) ** 2))
    assert ops.relu(x).dtype == dtype and f(x).dtype == dtype
    np.testing.assert_array_equal(np.asarray(jax.vmap(f)(x), np.float32),
                                  np.stack([np.asarray(f(x[i]), np.float32) for i in range(3)]))
    rx = np.asarray(x, np.float64)
    want = (2 * np.maximum(rx, 0)).astype(dtype).astype(np.float64)  # d/dx relu(x)^2 = 2 relu(x)
    np.testing.assert_array_equal(np.asarray(f(x), np.float64), want)


def test_backward_keeps_the_output_not_the_input():
    x = jnp.array([-3.0, -1.0, 0.5, 2.0], jnp.float32)
    _, vjp_fn = jax.vjp(ops.relu, x)
    res = jax.tree_util.tree_leaves(vjp_fn)
    assert len(res) == 1
    np.testing.assert_array_equal(np.asarray(res[0]), [0.0, 0.0, 0.5, 2.0])  # relu(x) itself
    _, vjp_ref = jax.vjp(jax.nn.relu, x)  # for contrast: jax.nn.relu keeps a mask of its input
    assert any(leaf.dtype == jnp.bool_ for leaf in jax.tree_util.tree_leaves(vjp_ref))


def test_grad_from_input_argument_and_errors():
    x = jnp.array([-1.0, 1.0])
    _, vjp_fn = jax.vjp(functools.partial(ops.relu, grad_from="input"), x)
    assert any(leaf.dtype == jnp.bool_ for leaf in jax.tree_util.tree_leaves(vjp_fn))
    _, vjp_fn = jax.vjp(ops.relu, x)
    assert not any(leaf.dtype == jnp.bool_ for leaf in jax.tree_util.tree_leaves(vjp_fn))
    with pytest.raises(ValueError, match="grad_from"):
        ops.relu(x, grad_from="bogus")
    with pytest.raises(TypeError, match="float"):
        ops.relu(jnp.array([1, 2], jnp.int32))
