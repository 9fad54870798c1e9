"""Sharded grasp search and MJX validation equal the unsharded ones. The sharded calls run in one subprocess
with 4 forced CPU devices (the device count is fixed when JAX starts, so it cannot change inside this test
process); each test asserts on its part of that run.

MJX: the reference is the unsharded ``run_mjx`` of the test cube's 5-candidate batch (conftest's session
fixture ``cube_mjx``, shared with tests/test_sim.py and built with the same cheap XLA options as the
subprocess), so this file adds one MJX compile, the sharded one. The candidates travel to the subprocess in an
.npz file; its results come back in another.
"""
import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

pytestmark = pytest.mark.xdist_group("cube_validation")     # with test_sim.py: one plan, one reference compile

# The flags jax_disable_most_optimizations sets (conftest.cheap_compiles), for the whole subprocess: the
# sharded MJX build matches the reference's build options; MJX compiles take about half as long.
CHEAP_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"

SCRIPT = textwrap.dedent("""
    import os, sys, json, traceback
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4 " + sys.argv[3]
    os.environ["JAX_PLATFORMS"] = "cpu"
    import jax, jax.numpy as jnp, numpy as np
    from jax.sharding import PartitionSpec as P
    from jaxhand.kinematics import ik
    from jaxhand.world import objects
    from jaxhand import paper_hand, sim
    from jaxhand.sim.sharding import batch_mesh, run_sharded, solve_sharded, validate_sharded
    assert len(jax.devices()) == 4, jax.devices()
    hand = paper_hand()
    mesh = batch_mesh()
    status = {}

    def ik_part():
        rng = np.random.default_rng(0)
        lo, hi = np.asarray(hand.lower), np.asarray(hand.upper)
        q = jnp.asarray(lo + rng.uniform(size=(10, 21)) * (hi - lo), jnp.float32)
        tips = hand.fk(q).fingertips
        key = jax.random.PRNGKey(3)
        mask = np.ones((10, 5), bool); mask[::3, 4] = False
        # per-row masks and wrist angles travel sharded with the targets (the held-wrist solve; the coupled
        # solve's rows are independent of each other too: tests/test_ik.py's batch-equals-rows test)
        wrist = jnp.asarray(q[:, 0])
        ref = ik.solve(hand, tips, key, fingers=mask, wrist_target=wrist, num_seeds=4, max_iters=20)
        out = solve_sharded(hand, tips, key, mesh=mesh, fingers=mask, wrist_target=wrist, num_seeds=4,
                            max_iters=20)
        assert out.q.shape == (10, 21), out.q.shape
        np.testing.assert_allclose(np.asarray(out.q[:, 0]), np.asarray(wrist), atol=1e-6)  # each row's own wrist
        np.testing.assert_allclose(np.asarray(out.q), np.asarray(ref.q), atol=1e-5)
        np.testing.assert_array_equal(np.asarray(out.success), np.asarray(ref.success))
        placed = jax.device_put(jnp.zeros((12, 5, 3)),
                                jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch")))
        assert len(placed.sharding.device_set) == 4
        assert 0 < float(np.mean(np.asarray(ref.success))), "no IK target solved: a vacuous comparison"

    def mjx_part():
        inp = np.load(sys.argv[1])
        c5 = sim.GraspCandidates(**{k: jnp.asarray(inp[k]) for k in
                                    ("wrist_pos", "wrist_quat", "approach", "q_pre", "q_close")})
        spec = objects.ObjectSpec("cube", (float(inp["size"]),), mass=float(inp["mass"]))
        # a first use of a validator's MJX model inside a shard_map trace must not tie it to that mesh:
        # a cheap function of it under a 4-device mesh, then a 2-device one, then no mesh
        v2 = sim.GraspValidator(hand, spec)
        f = lambda x: x + v2.mjx_model.body_mass.sum()
        x = jnp.arange(4.0)
        for m in (mesh, batch_mesh(jax.devices()[:2])):
            y = jax.jit(jax.shard_map(f, mesh=m, in_specs=P("batch"), out_specs=P("batch"), check_vma=False))(x)
            np.testing.assert_allclose(np.asarray(y), np.arange(4.0) + np.sum(v2.model.body_mass), rtol=1e-6)
        np.testing.assert_allclose(float(jax.jit(f)(1.0)), 1.0 + np.sum(v2.model.body_mass), rtol=1e-6)
        # the real run, sharded first on a fresh validator (its MJX model is first built in the trace)
        v = sim.GraspValidator(hand, spec)
        rec, out = run_sharded(v, c5, mesh=mesh)                     # 5 rows on 4 devices: padded to 8
        c8 = sim.GraspCandidates.concatenate([c5, c5[np.array([0, 1, 2])]])
        out8 = validate_sharded(v, c8, mesh=mesh)                    # 8 rows: no padding, the same compile
        facts = dict(devices5=len(out.success.sharding.device_set), devices8=len(out8.success.sharding.device_set),
                     spec8=str(out8.success.sharding.spec), want_spec=str(P("batch")))
        res = {"res5_" + k: val for k, val in out.numpy().items()}
        res.update({"res8_" + k: val for k, val in out8.numpy().items()})
        res.update({"rec5_" + k: np.asarray(val) for k, val in rec.items()})
        np.savez(os.path.join(sys.argv[2], "mjx.npz"), **res)
        with open(os.path.join(sys.argv[2], "mjx.json"), "w") as fh:
            json.dump(facts, fh)

    for name, part in (("ik", ik_part), ("mjx", mjx_part)):
        try:
            part()
            status[name] = "OK"
        except Exception:
            status[name] = traceback.format_exc()
    with open(os.path.join(sys.argv[2], "status.json"), "w") as fh:
        json.dump(status, fh)
""")


@pytest.fixture(scope="module")
def sharded(cube_validation, tmp_path_factory):
    """Runs SCRIPT once on the cube batch; returns (status per part, output dir, subprocess output)."""
    out = tmp_path_factory.mktemp("sharded")
    b = cube_validation["batch"]
    np.savez(out / "cands.npz", size=cube_validation["spec"].size[0], mass=cube_validation["spec"].mass,
             **{f.name: np.asarray(getattr(b, f.name)) for f in dataclasses.fields(b)})
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(out / "cands.npz"), str(out), CHEAP_XLA_FLAGS],
                       capture_output=True, text=True, env=env, timeout=900)
    log = r.stdout[-2000:] + r.stderr[-4000:]
    assert r.returncode == 0, log
    return json.load(open(out / "status.json")), out, log


def test_sharded_ik_equals_unsharded(sharded):
    status, _, log = sharded
    assert status["ik"] == "OK", status["ik"] + log


def test_sharded_mjx_validation_equals_unsharded(sharded, cube_mjx):
    status, out, log = sharded
    assert status["mjx"] == "OK", status["mjx"] + log
    got = np.load(out / "mjx.npz")
    facts = json.load(open(out / "mjx.json"))
    ref_rec, r = cube_mjx
    o = {k[5:]: got[k] for k in got.files if k.startswith("res5_")}
    assert o["success"].shape == (5,) and got["rec5_qpos"].shape == ref_rec["qpos"].shape, got["rec5_qpos"].shape
    assert facts["devices5"] == 4
    for k in ("success", "lifted", "held", "penetration_ok", "table_ok", "unstable", "invalid"):
        np.testing.assert_array_equal(o[k], r[k], err_msg=k)
    # measures to 1e-5 and checkpoint records to 5e-5 on the well-conditioned rows: the per-device program
    # (2 rows) rounds a little differently from the 5-row one (measured: 1e-7 in the measures, 1.1e-5 in one
    # of the 408 record values after 300 steps); the deep candidate (row 4) crashes chaotically into the cube
    # and the table, which grows those differences to ~3e-4 (its verdicts above still agree). A row mix-up or
    # a padding leak moves these values by centimetres.
    ok = np.array([0, 1, 2, 3])
    for k in ("lift", "displacement", "penetration", "table_penetration"):
        np.testing.assert_allclose(o[k][ok], r[k][ok], atol=1e-5, equal_nan=True, err_msg=k)
    for k in ("qpos", "penetration", "max_speed"):
        np.testing.assert_allclose(got["rec5_" + k][ok], ref_rec[k][ok], atol=5e-5, err_msg=k)
    assert r["invalid"][3] and not r["invalid"][[0, 1, 2, 4]].any(), r["invalid"]
    assert r["success"][:2].all() and not r["success"][2:].any(), r["success"]   # not a vacuous comparison
    # 8 rows (no padding): the verdicts stay split over the 4 devices; rows 5-7 repeat rows 0-2 on other
    # devices and get their verdicts
    assert facts["devices8"] == 4 and facts["spec8"] == facts["want_spec"], facts
    for k in ("success", "invalid", "unstable"):
        np.testing.assert_array_equal(got["res8_" + k], np.concatenate([r[k], r[k][:3]]), err_msg=k)
    np.testing.assert_allclose(got["res8_lift"][[0, 1, 2, 3, 5, 6, 7]], np.concatenate([r["lift"][:4], r["lift"][:3]]),
                               atol=1e-5, equal_nan=True)


def test_validate_sharded_bad_axis():
    from jaxhand.sim.sharding import batch_mesh, validate_sharded

    with pytest.raises(ValueError, match="not an axis"):
        validate_sharded(object(), None, mesh=batch_mesh(), axis="nope")
