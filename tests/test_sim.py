"""jaxhand.sim: batched grasp validation in MJX and MuJoCo C (mujoco.rollout).

One MJX compile of GraspValidator.run_mjx for the whole file (the session fixture ``cube_mjx`` in
conftest.py, shared with tests/test_sharding.py): a batch with a known-good top-down grasp of a 5 cm cube
(tripod pinch and power pre-shapes from jaxhand.planning.grasp), the same grasp 25 cm away from the cube (an
empty-handed lift), one with NaN in its closing targets, and one driven 6 cm too deep (through the table).
The C engine runs the same batch; a second MJX compile is RobustValidator's. References: NumPy re-implementations of the schedule and criteria written
here from the module's documented definitions, and MuJoCo's own geometry for the hand's lowest point.
"""
import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxhand.world import objects
from jaxhand import sim
from jaxhand.kinematics import hand as H
from jaxhand.world import mjcf

from conftest import cheap_compiles

# One worker runs this file and tests/test_sharding.py (conftest: loadgroup), so the session fixtures
# cube_validation (the grasp plan) and cube_mjx (the MJX compile) are built once for both.
pytestmark = pytest.mark.xdist_group("cube_validation")


@pytest.fixture(scope="module", autouse=True)
def _cheap_compiles(cube_validation):
    """Every compile of this file at XLA optimization level 0 (the MJX rollouts, and the many small evaluate /
    control-schedule functions, compiled per validator and batch size): compiles dominate here, and the
    compiled code runs a few seconds in all. The grasp plan (cube_validation: its IK runs long) is built first,
    with the default options."""
    with cheap_compiles():
        yield


def test_static_boxes_block_the_approach(cube_validation):
    """A fixed slab 3 cm above the cube (where the descending hand passes) makes the known-good grasps fail;
    the same slab 1 m away changes no verdict, and neither does a box inside the cube (static boxes stop the
    hand, never the object); bad rows are rejected by name."""
    cv = cube_validation
    top = float(cv["pos"][2]) + 0.025
    good = cv["batch"][np.array(GOOD)]
    verdict = lambda boxes: sim.GraspValidator(cv["hand"], cv["spec"], static_boxes=boxes).validate_c(
        good, nthread=2).numpy()
    near = verdict([[0.0, 0.0, top + 0.03, 0.08, 0.08, 0.005]])
    far = verdict([[1.0, 1.0, top + 0.03, 0.08, 0.08, 0.005]])
    inside = verdict([[*np.asarray(cv["pos"], np.float64)[:3], 0.01, 0.01, 0.01]])
    free = verdict(np.zeros((0, 6)))
    assert free["success"].all() and not near["success"].any()
    for k in ("success", "lift", "displacement"):
        np.testing.assert_allclose(far[k], free[k])
        np.testing.assert_allclose(inside[k], free[k])
    m = sim.GraspValidator(cv["hand"], cv["spec"], static_boxes=[[1.0, 1.0, 0.1, 0.01, 0.02, 0.03]]).model_c
    g = m.geom("static0")
    assert g.bodyid[0] == 0 and np.allclose(g.size, [0.01, 0.02, 0.03])
    assert m.geom_contype[g.id] == sim.STATIC_CONTYPE and m.geom_conaffinity[g.id] == sim.STATIC_CONAFFINITY
    with pytest.raises(ValueError, match="static_boxes"):
        sim.validation_xml(cv["hand"], cv["spec"], cv["pos"], static_boxes=[[0, 0, 0, 0.01, -0.01, 0.01]])


@pytest.fixture(scope="module")
def cube_c(cube_validation):
    """``(records, verdicts)`` of the C engine on the same batch (chunk 3: two rollout calls, padding)."""
    rec, res = cube_validation["v"].run_c(cube_validation["batch"], nthread=2, chunk=3)
    return jax.tree.map(np.asarray, rec), res.numpy()


GOOD, EMPTY, NAN, DEEP = [0, 1], 2, 3, 4


@pytest.mark.parametrize("engine", ["mjx", "c"])
def test_known_good_grasp_succeeds_and_empty_lift_fails(engine, request, cube_validation):
    _, r = request.getfixturevalue("cube_mjx" if engine == "mjx" else "cube_c")
    cfg = cube_validation["v"].config
    assert r["success"][GOOD].all(), {k: v[GOOD] for k, v in r.items()}
    assert (r["lift"][GOOD] >= cfg.min_lift).all() and (r["displacement"][GOOD] <= cfg.max_displacement).all()
    assert not r["success"][EMPTY] and not r["lifted"][EMPTY] and abs(r["lift"][EMPTY]) < 0.005
    assert not r["unstable"][EMPTY]
    # NaN candidate: flagged, never a crash
    assert r["invalid"][NAN] and r["unstable"][NAN] and not r["success"][NAN]
    assert not r["invalid"][[0, 1, 2, 4]].any()
    # driven through the table: a failure
    assert not r["success"][DEEP]


def test_mjx_and_c_agree(cube_mjx, cube_c):
    (rec_m, m), (rec_c, c) = cube_mjx, cube_c
    assert sim.agreement(sim.ValidationResult(**m), sim.ValidationResult(**c)) == 1.0
    # measures agree where the physics is well conditioned (the deep candidate crashes chaotically into the
    # cube and table: both engines fail it, with different numbers)
    ok = np.zeros(len(m["success"]), bool)
    ok[GOOD + [EMPTY]] = True
    np.testing.assert_allclose(m["lift"][ok], c["lift"][ok], atol=5e-3)
    np.testing.assert_allclose(m["displacement"][ok], c["displacement"][ok], atol=5e-3)
    np.testing.assert_allclose(m["penetration"][ok], c["penetration"][ok], atol=2e-3)
    np.testing.assert_allclose(rec_m["qpos"][ok, 0, :27], rec_c["qpos"][ok, 0, :27], atol=5e-3)
    assert not rec_c["reset"].any()


def test_schedule_matches_reference(cube_validation):
    c = cube_validation
    v, batch = c["v"], c["batch"]
    cfg = v.config
    ctrl = np.asarray(v.controls(batch), np.float64)          # [B, T, 31]
    q0 = np.asarray(v.initial_qpos(batch), np.float64)
    assert ctrl.shape == (5, cfg.total_steps, 31) and cfg.total_steps == 300
    b = 1
    wp = np.asarray(batch.wrist_pos[b], np.float64)
    a = np.asarray(batch.approach[b], np.float64)
    a /= np.linalg.norm(a)
    start = wp - cfg.approach_distance * a
    np.testing.assert_allclose(q0[b, :3], start, atol=1e-6)
    ta, tc, tl, th, td = cfg.approach_steps, cfg.close_steps, cfg.lift_steps, cfg.hold_steps, cfg.disturb_steps
    s = lambda x: np.clip(x, 0, 1) ** 2 * (3 - 2 * np.clip(x, 0, 1))
    for t in (0, ta // 2, ta - 1, ta + tc - 1, ta + tc + tl // 2, ta + tc + tl - 1, 299):
        pos = start + (wp - start) * s((t + 1) / ta) + np.array([0, 0, cfg.lift_height]) * s((t + 1 - ta - tc) / tl)
        np.testing.assert_allclose(ctrl[b, t, :3], pos, atol=1e-5)
        qt = np.asarray(batch.q_pre[b]) + (np.asarray(batch.q_close[b]) - np.asarray(batch.q_pre[b])) * s(
            (t + 1 - ta) / tc)
        qt = np.clip(qt, np.asarray(c["hand"].lower), np.asarray(c["hand"].upper))
        np.testing.assert_allclose(ctrl[b, t, 6:28], qt[mjcf.GEAR_JOINT], atol=1e-5)
    # hinge targets: the candidate's orientation, constant
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(batch.wrist_quat[b], np.float64))
    _, R2 = mjcf.mount_pose(ctrl[b, 0, :6])
    np.testing.assert_allclose(np.asarray(R2), R.reshape(3, 3), atol=1e-5)
    assert np.ptp(ctrl[b, :, 3:6], axis=0).max() < 1e-6
    # disturbance: 0 before, then +x -x +y -y +z -z at disturb_accel * mass newtons
    t0 = ta + tc + tl + th
    assert np.all(ctrl[b, :t0, 28:] == 0)
    f = cfg.disturb_accel * 0.1
    dirs = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
    for j, dvec in enumerate(dirs):
        want = np.broadcast_to(f * np.array(dvec, np.float64), (td, 3))
        np.testing.assert_allclose(ctrl[b, t0 + j * td: t0 + (j + 1) * td, 28:], want, atol=1e-6)
    # the motors act on the object's free joint along world x, y, z
    m = v.model
    for k, ax in enumerate("xyz"):
        act = m.actuator(f"disturb_{ax}")
        assert m.actuator_trnid[act.id, 0] == m.joint("object_free").id
        np.testing.assert_allclose(m.actuator_gear[act.id], np.eye(6)[k])


def test_contact_pruning_and_models():
    from mujoco import mjx
    from mujoco.mjx._src import collision_driver

    hand = H.paper_hand()
    rng = np.random.default_rng(1)
    for kind in ("cube", "cup", "bowl", "bottle"):
        spec = objects.sample_object(kind, rng)
        v = sim.GraspValidator(hand, spec)
        m = v.model
        obj = {m.body("object").id}
        pairs = list(collision_driver.geom_pairs(m))
        assert pairs
        for g1, g2, _ in pairs:
            b1, b2 = m.geom_bodyid[g1], m.geom_bodyid[g2]
            # every pair involves the object; the other side is the hand or the table (world body)
            assert (b1 in obj) != (b2 in obj), (m.geom(g1).name, m.geom(g2).name)
            assert collision_driver.has_collision_fn(m.geom_type[g1], m.geom_type[g2])
        n_expected = len(v.hand_geoms) * len(v.object_geoms) + len(v.object_geoms)
        assert len(pairs) == n_expected
        mjx.put_model(m)
        assert v.model_c.nsensor == 1 and m.nsensor == 0
        assert m.nq == 34 and m.nu == 31 and m.opt.timestep == v.config.timestep
        np.testing.assert_allclose(v.object_mass, spec.mass, rtol=1e-5)   # MJCF prints 6 digits


def test_hand_lowest_point_matches_mujoco_geometry(cube_validation):
    c = cube_validation
    v = c["v"]
    m = v.model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(2)
    hand = c["hand"]
    qs = np.zeros((5, 34))
    qs[:, :3] = rng.normal(size=(5, 3)) * 0.1
    qs[:, 3:6] = rng.uniform(-np.pi, np.pi, (5, 3))
    qs[:, 6:27] = rng.uniform(np.asarray(hand.lower), np.asarray(hand.upper), (5, 21))
    got = np.asarray(jax.jit(v.hand_lowest_z)(jnp.asarray(qs, jnp.float32)))     # one batched call: [5]
    assert got.shape == (5,)
    for q, z in zip(qs, got):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        low = np.inf
        for g in v.hand_geoms:
            assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
            axis_z = d.geom_xmat[g].reshape(3, 3)[2, 2]
            r, half = m.geom_size[g, 0], m.geom_size[g, 1]
            low = min(low, d.geom_xpos[g, 2] - abs(axis_z) * half - r)
        assert abs(float(z) - low) < 2e-5


def _records(v, B=6):
    """Synthetic checkpoint records: object lifted 8 cm with the hand and held still."""
    q = np.tile(np.asarray(v.model.qpos0, np.float32), (B, 3, 1))
    q[:, :, 0:3] = [0.0, 0.0, 0.3]
    q[:, 1:, 2] += 0.08
    q[:, 1:, 29] += 0.08
    return dict(qpos=q, penetration=np.zeros((B, 3), np.float32), max_speed=np.ones(B, np.float32),
                reset=np.zeros(B, bool), invalid=np.zeros(B, bool))


def test_evaluate_thresholds(cube_validation):
    v = cube_validation["v"]
    cfg = v.config
    rec = _records(v)
    rec["qpos"][1, 2, 29] = v.object_z0 + cfg.min_lift - 0.004          # not lifted enough at the end
    rec["qpos"][2, 2, 27] += cfg.max_displacement + 0.003                 # slipped in the hand
    rec["penetration"][3, 1] = cfg.max_penetration + 0.002                # fingers inside the object
    rec["max_speed"][4] = cfg.max_speed * 2                               # unstable
    rec["qpos"][5, 0, 2] = cfg.table_z + 0.005                            # hand lowered into the table
    ev = jax.jit(v.evaluate)
    res = ev(rec).numpy()
    np.testing.assert_array_equal(res["success"], [True, False, False, False, False, False])
    np.testing.assert_array_equal(res["lifted"][:4], [True, False, True, True])
    assert not res["held"][2] and res["held"][0]
    assert not res["penetration_ok"][3] and res["penetration_ok"][2]
    assert res["unstable"][4] and math.isnan(res["lift"][4])
    assert not res["table_ok"][5] and res["table_ok"][0]
    # reference values from the definitions
    low0 = float(v.hand_lowest_z(jnp.asarray(rec["qpos"][0, 0])))
    np.testing.assert_allclose(res["table_penetration"][0], cfg.table_z - low0, atol=1e-6)
    np.testing.assert_allclose(res["lift"][0], 0.08, atol=1e-6)
    np.testing.assert_allclose(res["displacement"][2], cfg.max_displacement + 0.003, atol=1e-6)
    # a rotated hand: the displacement is measured in the hand frame
    rec2 = _records(v)       # same batch shape: the jitted evaluate is reused
    rec2["qpos"][0, 1:, 3] = 0.7                       # yaw the mount at hold and end ...
    rec2["qpos"][0, 2, 3] = 0.7 + 0.1                  # ... and 0.1 rad more at the end
    p_h = rec2["qpos"][0, :, :3].astype(np.float64)
    p_o = rec2["qpos"][0, :, 27:30].astype(np.float64)
    rel = []
    for k in (1, 2):
        yaw = rec2["qpos"][0, k, 3]
        Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        rel.append(Rz.T @ (p_o[k] - p_h[k]))
    res2 = ev(rec2).numpy()
    np.testing.assert_allclose(res2["displacement"][0], np.linalg.norm(rel[1] - rel[0]), atol=1e-6)


def test_bad_inputs(cube_validation):
    c = cube_validation
    v = c["v"]
    good = c["batch"][np.array([0])]
    with pytest.raises(ValueError, match="q_close"):
        v.validate_c(dataclasses.replace(good, q_close=jnp.zeros((1, 20))))
    with pytest.raises(ValueError, match="batch size"):
        v.validate_c(dataclasses.replace(good, wrist_pos=jnp.zeros((2, 3))))
    with pytest.raises(ValueError, match="cone"):
        sim.ValidationConfig(cone="round")
    with pytest.raises(ValueError, match="identity mount"):
        sim.validation_xml(H.two_hand_rig().right, c["spec"], (0, 0, 0.025))
    with pytest.raises(ValueError, match="engine"):
        sim.validation_xml(c["hand"], c["spec"], (0, 0, 0.025), engine="gpu")
    with pytest.raises(TypeError, match="ValidationConfig"):
        sim.GraspValidator(c["hand"], c["spec"], config=object())


def test_mjx_model_built_inside_a_trace_is_concrete(cube_validation):
    """A first use of ``mjx_model`` inside ``jit`` must not cache that trace's tracers."""
    c = cube_validation
    v = sim.GraspValidator(c["hand"], c["spec"])
    out = jax.jit(lambda x: v.mjx_model.body_mass.sum() + x)(1.0)
    leaves = jax.tree.leaves(v.mjx_model)
    assert not any(isinstance(x, jax.core.Tracer) for x in leaves)
    np.testing.assert_allclose(float(out), 1.0 + float(np.sum(v.model.body_mass)), rtol=1e-6)


@pytest.fixture(scope="module")
def robust_setup(cube_validation):
    """Two hypotheses of the test cube: nominal, and a heavy (2.5 kg) slippery (0.2) 5.6 cm one 3 mm off."""
    c = cube_validation
    spec = c["spec"]
    heavy = dataclasses.replace(spec, size=(0.056,), mass=2.5, friction=(0.2, 0.005, 1e-4))
    hyps = [(spec, (0.0, 0.0, objects.object_rest_z(spec)), None),
            (heavy, (0.003, -0.002, objects.object_rest_z(heavy)), None)]
    batch = c["batch"][np.array([0, 1, 2])]                           # good pinch, good power, empty
    return dict(c, rv=sim.RobustValidator(c["hand"], hyps), rbatch=batch, hyps=hyps)


def test_robust_validator_c_rows_equal_per_hypothesis_validation(robust_setup):
    """Candidates x hypotheses in one rollout call: each hypothesis's rows equal a separate GraspValidator on
    that object (its own size, pose, mass and friction; the disturbance scales with its mass)."""
    r = robust_setup
    rv, batch = r["rv"], r["rbatch"]
    rec, res = rv.run_c(batch, nthread=2)
    res = res.numpy()
    assert res["success"].shape == (2, 3) and rec["qpos"].shape[0] == 6
    for k, (spec, pos, quat) in enumerate(r["hyps"]):
        ref = sim.GraspValidator(r["hand"], spec, pos, quat).run_c(batch, nthread=2)[1].numpy()
        np.testing.assert_array_equal(res["success"][k], ref["success"])
        np.testing.assert_allclose(res["displacement"][k], ref["displacement"], atol=1e-6)
        np.testing.assert_allclose(res["lift"][k], ref["lift"], atol=1e-6)
    np.testing.assert_allclose(rv.force[1] / rv.force[0], 25.0, rtol=1e-3)
    assert res["success"][0, :2].all() and not res["success"][:, 2].any()


def test_robust_validator_rejects_mixed_kinds_and_mjx_size_changes(robust_setup):
    r = robust_setup
    with pytest.raises(ValueError, match="one object kind"):
        sim.RobustValidator(r["hand"], [(r["spec"], None), (objects.ObjectSpec("ball", (0.03,)), None)])
    with pytest.raises(ValueError, match="at least one"):
        sim.RobustValidator(r["hand"], [])
    with pytest.raises(ValueError, match="geometry"):
        r["rv"].mjx_rows()                                  # the heavy hypothesis is bigger
    bspec = objects.ObjectSpec("ball", (0.03,))
    ball = (bspec, (0.12, 0.0, objects.object_rest_z(bspec)), None)
    with pytest.raises(ValueError, match="one obstacle list per hypothesis"):
        sim.RobustValidator(r["hand"], r["hyps"], hypothesis_obstacles=[[ball]])
    moved = (ball[0], np.asarray(ball[1]) + [0.004, -0.003, 0.0], None)
    per = sim.RobustValidator(r["hand"], r["hyps"][:1] * 2, hypothesis_obstacles=[[ball], [moved]])
    q0, q1 = (v.model_c.qpos0[-7:-4] for v in per.validators)              # the ball's rest position per model
    np.testing.assert_allclose(q1 - q0, [0.004, -0.003, 0.0], atol=1e-9)
    # each row's neighbour_shift is measured from its own hypothesis's ball (else row 1 would read 5 mm)
    ns = per.validate_c(r["rbatch"][np.array([0])], nthread=2).numpy()["neighbour_shift"]
    assert ns.shape == (2, 1) and (ns < 1e-3).all(), ns
    with pytest.raises(ValueError, match="need the C engine"):
        per.run_mjx(r["rbatch"])


def test_robust_validator_mjx_matches_c_on_shared_geometry(cube_validation, cube_hypotheses):
    """MJX rows: hypotheses that share the geometry (mass, friction and pose differ) in one compiled model;
    verdicts as the C engine's per-hypothesis models."""
    c = cube_validation
    rv = sim.RobustValidator(c["hand"], cube_hypotheses)
    batch = c["batch"][np.array([0, 1, 2])]
    rec_m, res_m = rv.run_mjx(batch)
    res_m = res_m.numpy()
    res_c = rv.validate_c(batch, nthread=2).numpy()
    assert res_m["success"].shape == (2, 3)
    np.testing.assert_array_equal(res_m["success"], res_c["success"])
    # the mass-dependent constants (inverse weights: contact softness) follow the row's hypothesis, so the
    # heavier object's measures match its own C model, not the nominal one's
    for k in ("lift", "displacement", "penetration"):
        np.testing.assert_allclose(res_m[k], res_c[k], atol=1e-3, err_msg=k)
    # the empty lift leaves the second hypothesis's object where it was put; its disturbance is 3x
    np.testing.assert_allclose(np.asarray(rec_m["qpos"])[5, 0, 27:29], [0.002, -0.002], atol=1e-5)
    np.testing.assert_allclose(rv.force[1] / rv.force[0], 3.0, rtol=1e-3)


def test_neighbour_shift_and_tilt_match_mujoco(cube_validation):
    """A light can 1.5 cm beside the cube, where the top grasps' fingers open: the verdict's neighbour_shift /
    neighbour_tilt equal the can's displacement on the table and the lean of its axis that MuJoCo's own body
    pose gives after the run (mj_step, state after T - 1 steps); without obstacles both are exactly 0, and a
    can 1 m away neither moves nor leans."""
    cv = cube_validation
    good = cv["batch"][np.array(GOOD)]
    can = objects.ObjectSpec("can", (0.02, 0.12), mass=0.05)
    at = lambda x: ((can, np.array([x, 0.0, objects.object_rest_z(can)]), None),)  # noqa: E731
    v = sim.GraspValidator(cv["hand"], cv["spec"], obstacles=at(0.06))
    res = v.validate_c(good, nthread=2).numpy()
    m, d = v.model_c, mujoco.MjData(v.model_c)
    ctrl = np.asarray(v.controls(good), np.float64)
    q0 = np.asarray(v.initial_qpos(good), np.float64)
    body = m.body("obstacle0").id
    for b in range(good.batch_size):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = q0[b]
        for t in range(v.T - 1):
            d.ctrl[:] = ctrl[b, t]
            mujoco.mj_step(m, d)
        mujoco.mj_kinematics(m, d)
        shift = np.linalg.norm(d.xpos[body][:2] - [0.06, 0.0])
        tilt = np.arccos(np.clip(d.xmat[body].reshape(3, 3)[2, 2], -1, 1))
        assert res["neighbour_shift"][b] == pytest.approx(shift, abs=1e-5)
        assert res["neighbour_tilt"][b] == pytest.approx(tilt, abs=1e-4)
    assert res["neighbour_shift"].max() > 0.003 or res["neighbour_tilt"].max() > 0.05   # it was touched
    alone = sim.GraspValidator(cv["hand"], cv["spec"]).validate_c(good, nthread=2).numpy()
    assert (alone["neighbour_shift"] == 0).all() and (alone["neighbour_tilt"] == 0).all()
    far = sim.GraspValidator(cv["hand"], cv["spec"], obstacles=at(1.0)).validate_c(good, nthread=2).numpy()
    assert (far["neighbour_shift"] < 1e-3).all() and (far["neighbour_tilt"] < 1e-2).all()


def test_mjx_import_prints_no_warp_noise():
    """MJX's optional Warp backend prints "Failed to import warp" when NVIDIA Warp is absent; jaxhand's import
    of MJX keeps that out of a user's output (and passes anything else on)."""
    import os
    import subprocess
    import sys

    code = "from jaxhand.sim import engines as s; m = s.import_mjx(); assert m.__name__ == 'mujoco.mjx'; print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
