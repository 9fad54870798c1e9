"""Sharded grasp search equals the unsharded one: run in a subprocess with 4 forced CPU devices (the device
count is fixed when JAX starts, so it cannot change inside this test process)."""
import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import os
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    os.environ["JAX_PLATFORMS"] = "cpu"
    import jax, jax.numpy as jnp, numpy as np
    from jaxhand import paper_hand, ik
    from jaxhand.sharding import batch_mesh, solve_sharded
    assert len(jax.devices()) == 4, jax.devices()
    hand = paper_hand()
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(hand.lower), np.asarray(hand.upper)
    q = jnp.asarray(lo + rng.uniform(size=(10, 21)) * (hi - lo), jnp.float32).at[:, 0].set(0.0)
    tips = hand.fk(q).fingertips
    key = jax.random.PRNGKey(3)
    mask = np.ones((10, 5), bool); mask[::3, 4] = False
    ref = ik.solve(hand, tips, key, fingers=mask, num_seeds=4, max_iters=20)
    mesh = batch_mesh()
    out = solve_sharded(hand, tips, key, mesh=mesh, fingers=mask, num_seeds=4, max_iters=20)
    assert out.q.shape == (10, 21), out.q.shape
    np.testing.assert_allclose(np.asarray(out.q), np.asarray(ref.q), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(out.success), np.asarray(ref.success))
    placed = jax.device_put(jnp.zeros((12, 5, 3)), jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch")))
    assert len(placed.sharding.device_set) == 4
    print("OK", float(np.mean(np.asarray(ref.success))))
""")


def test_sharded_ik_equals_unsharded():
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    assert "OK" in r.stdout
