"""jaxhand.sim.cpu_cholesky: MJX's batched CPU Choleskys as a loop of single-matrix LAPACK calls (jaxlib 0.10's
batched kernel blocks XLA's pool threads on each other: two concurrent batched Choleskys hung a 2-core machine)."""
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxhand.sim import cpu_cholesky  # noqa: F401  (importing sim installs the lowering)
from jaxhand import sim


def _spd(rng, shape, n):
    a = rng.normal(size=shape + (n, n))
    return (a @ np.swapaxes(a, -1, -2) + n * np.eye(n)).astype(np.float32)


def test_installed_where_jaxlib_needs_it():
    assert cpu_cholesky.install() == cpu_cholesky.needed()
    assert cpu_cholesky.install() == cpu_cholesky.needed()  # idempotent


@pytest.mark.parametrize("shape", [(5,), (2, 3), (0,)])
def test_batched_factors_equal_single_matrix_lapack_and_float64(shape):
    rng = np.random.default_rng(3)
    a = _spd(rng, shape, 7)
    got = np.asarray(jax.jit(jnp.linalg.cholesky)(a))
    assert got.shape == a.shape and got.dtype == np.float32
    flat = a.reshape(-1, 7, 7)
    one = jax.jit(jnp.linalg.cholesky)  # a single matrix: jaxlib's own LAPACK call
    want = np.stack([np.asarray(one(m)) for m in flat]).reshape(a.shape) if len(flat) else got
    np.testing.assert_array_equal(got, want)
    if len(flat):
        np.testing.assert_allclose(got, np.linalg.cholesky(a.astype(np.float64)), rtol=2e-5, atol=2e-5)
    g = jax.grad(lambda x: jnp.sum(jnp.linalg.cholesky(x)))(a)
    assert g.shape == a.shape and np.isfinite(np.asarray(g)).all()
    v = jax.vmap(jnp.linalg.cholesky)(a.reshape((-1, 7, 7)))
    np.testing.assert_array_equal(np.asarray(v).reshape(a.shape), got)


_REPRO = """
import os, numpy as np, jax, jax.numpy as jnp
import jaxhand.sim  # installs jaxhand.sim.cpu_cholesky
rng = np.random.default_rng(0)
def spd(b, n):
    a = rng.normal(size=(b, n, n)).astype(np.float32)
    return a @ a.transpose(0, 2, 1) + n * np.eye(n, dtype=np.float32)
mats = [jnp.asarray(spd(64, 40)) for _ in range(max(2, os.cpu_count() or 2))]
def body(c, _):
    outs = [jnp.linalg.cholesky(m + c) for m in mats]   # independent: XLA runs them concurrently
    return c + sum(o[:, 0, 0].sum() for o in outs) * 1e-9, None
f = jax.jit(lambda: jax.lax.scan(body, 0.0, None, length=200)[0])
for _ in range(3):
    jax.block_until_ready(f())
print("done")
"""


def test_concurrent_batched_choleskys_finish():
    """As many independent batched Choleskys as the machine has cores, in a scan: with jaxlib 0.10's own
    lowering this hangs for good on a 2-core machine (every pool thread waits on chunks queued behind it);
    with jaxhand's it finishes in seconds. Run in a subprocess so a hang fails the test instead of the suite."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    try:
        out = subprocess.run([sys.executable, "-c", _REPRO], capture_output=True, text=True, timeout=180, env=env)
    except subprocess.TimeoutExpired:
        pytest.fail("concurrent batched Choleskys deadlocked the CPU thread pool")
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("done")
