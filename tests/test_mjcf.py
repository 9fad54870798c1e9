"""jaxhand.world.mjcf: the D-H hand as MJCF. References: eq. (1) of the seed paper in float64 NumPy (written here),
Table 2 of the seed paper, and MuJoCo's own kinematics (always float64)."""
import math

import jax
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxhand.kinematics import hand as H
from jaxhand.world import mjcf

TABLE2_DEG = {  # seed paper, Table 2: knuckle -> (thumb, index, middle, ring, little) upper limits; lower = 0
    "base": (80, 40, 20, 20, 20),
    "first": (80, 90, 90, 90, 90),
    "second": (90, 108, 108, 108, 108),
    "third": (80, 90, 90, 90, 90),
}
FINGERS = ("thumb", "index", "middle", "ring", "little")
KNUCKLES = ("base", "first", "second", "third")


def _A(theta, d, a, alpha):
    """Eq. (1): Rot_z(theta) Trans_z(d) Trans_x(a) Rot_x(alpha), float64."""
    ct, st_, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([[ct, -st_ * ca, st_ * sa, a * ct],
                     [st_, ct * ca, -ct * sa, a * st_],
                     [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


def _ref_fingertips(hand, q):
    """Float64 fingertips from the hand's D-H tables (mount @ wrist.base @ A_w @ wrist.tool @ finger chain)."""
    f64 = lambda x: np.asarray(x, np.float64)
    w = hand.wrist
    T = f64(hand.mount) @ f64(w.base) @ _A(q[0] + f64(w.offset)[0], f64(w.d)[0], f64(w.a)[0], f64(w.alpha)[0])
    palm = T @ f64(w.tool)
    fd, fa, fal, fo = f64(hand.fingers.d), f64(hand.fingers.a), f64(hand.fingers.alpha), f64(hand.fingers.offset)
    tips = []
    for f in range(5):
        Tf = palm @ f64(hand.fingers.base)[f]
        for k in range(4):
            Tf = Tf @ _A(q[1 + 4 * f + k] + fo[f, k], fd[f, k], fa[f, k], fal[f, k])
        tips.append((Tf @ f64(hand.fingers.tool)[f])[:3, 3])
    return np.stack(tips)


_MODELS = {}


def _model(side):
    if side not in _MODELS:
        hand = H.paper_hand(side)
        _MODELS[side] = (hand, mjcf.hand_spec(hand).compile())
    return _MODELS[side]


@settings(max_examples=25, deadline=None)
@given(u=st.lists(st.floats(0.0, 1.0), min_size=21, max_size=21), side=st.sampled_from(["right", "left"]))
def test_fingertip_sites_match_dh_fk(u, side):
    hand, m = _model(side)
    lo, hi = np.asarray(hand.lower, np.float64), np.asarray(hand.upper, np.float64)
    q = lo + np.asarray(u) * (hi - lo)
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    sites = np.stack([d.site(s).xpos for s in mjcf.FINGERTIP_SITES])
    ref = _ref_fingertips(hand, q)
    np.testing.assert_array_less(np.abs(sites - ref), 1e-6)
    # and against jaxhand's own (float32) FK
    fk = _MODELS.setdefault(("fk", side), jax.jit(lambda q: hand.fk(q).fingertips))
    np.testing.assert_allclose(sites, np.asarray(fk(q), np.float64), atol=2e-6)


def test_joint_axes_match_dh():
    hand, m = _model("right")
    rng = np.random.default_rng(3)
    d = mujoco.MjData(m)
    for _ in range(5):
        q = rng.uniform(np.asarray(hand.lower), np.asarray(hand.upper))
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        z, o = (np.asarray(x, np.float64) for x in hand.joint_axes(q))
        for i, name in enumerate(hand.joint_names):
            j = m.joint(name).id
            np.testing.assert_allclose(d.xaxis[j], z[i], atol=1e-5)
            # anchors: points on the same axis (the line through o along z)
            diff = d.xanchor[j] - o[i]
            np.testing.assert_allclose(diff - (diff @ z[i]) * z[i], 0.0, atol=1e-5)


def test_joint_names_ranges_table2_and_gears():
    hand, m = _model("right")
    assert tuple(m.joint(i).name for i in range(m.njnt)) == tuple(hand.joint_names)
    for f, fname in enumerate(FINGERS):
        for k, kname in enumerate(KNUCKLES):
            j = m.joint(f"{fname}_{kname}")
            assert m.jnt_type[j.id] == mujoco.mjtJoint.mjJNT_HINGE
            np.testing.assert_allclose(m.jnt_range[j.id], [0.0, math.radians(TABLE2_DEG[kname][f])], atol=1e-9)
            assert m.jnt_limited[j.id]
    # 22 steering gears on 21 joints: two on the wrist, one per knuckle
    assert m.nu == mjcf.NUM_GEARS == 22
    trn = m.actuator_trnid[:, 0]
    np.testing.assert_array_equal(trn, mjcf.GEAR_JOINT)
    assert np.bincount(trn, minlength=21).tolist() == [2] + [1] * 20
    assert np.all(m.actuator_gaintype == mujoco.mjtGain.mjGAIN_FIXED)
    np.testing.assert_allclose(m.actuator_ctrlrange, m.jnt_range[mjcf.GEAR_JOINT])
    q = np.arange(21.0)
    np.testing.assert_array_equal(mjcf.gear_ctrl(q), np.concatenate([[0.0, 0.0], np.arange(1.0, 21.0)]))
    with pytest.raises(ValueError, match="21"):
        mjcf.gear_ctrl(np.zeros(20))
    assert m.nsite >= 5 and all(m.site(s).id >= 0 for s in mjcf.FINGERTIP_SITES)


def test_geoms_supported_and_no_self_contact_at_rest():
    from mujoco import mjx
    from mujoco.mjx._src import collision_driver

    hand, m = _model("right")
    colliding = (m.geom_contype | m.geom_conaffinity) > 0
    # capsules only: no box-box / GJK mesh functions for MJX to compile and run
    assert set(m.geom_type[colliding].tolist()) == {int(mujoco.mjtGeom.mjGEOM_CAPSULE)}
    assert set(m.geom_type[~colliding].tolist()) <= {int(mujoco.mjtGeom.mjGEOM_BOX)}   # the visual palm
    pairs = list(collision_driver.geom_pairs(m))
    assert pairs, "self collision pairs expected in the standalone model"
    for g1, g2, _ in pairs:
        assert collision_driver.has_collision_fn(m.geom_type[g1], m.geom_type[g2])
    mjx.put_model(m)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    assert d.ncon == 0
    # neighbouring links are excluded: no pair between a body and its parent link / the palm and a first phalanx
    ex = {(m.exclude_signature[i] >> 16, m.exclude_signature[i] & 0xFFFF) for i in range(m.nexclude)}
    for f in FINGERS:
        b1, b2 = m.body(f"{f}_link1").id, m.body(f"{f}_link2").id
        assert (min(b1, b2), max(b1, b2)) in ex
        p = m.body("palm").id
        assert (min(p, b1), max(p, b1)) in ex
    # mass: an adult-hand-sized robot hand
    assert 0.1 < m.body_subtreemass[m.body("base").id] < 1.5


def test_mounted_hand_pose_and_mjx():
    from mujoco import mjx

    hand = H.paper_hand("right")
    m = mjcf.mounted_hand_spec(hand).compile()
    mjx.put_model(m)
    assert tuple(m.joint(i).name for i in range(6)) == mjcf.MOUNT_JOINTS
    assert m.nu == 6 + 22 and m.nq == 27
    assert m.ngeom and len(list(__import__("mujoco.mjx._src.collision_driver", fromlist=["x"]).geom_pairs(m))) == 0
    rng = np.random.default_rng(0)
    d = mujoco.MjData(m)
    for _ in range(10):
        pos = rng.normal(size=3) * 0.3
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        q6 = np.asarray(mjcf.mount_qpos(pos, quat), np.float64)
        d.qpos[:6] = q6
        d.qpos[6:] = 0.0
        mujoco.mj_kinematics(m, d)
        R_ref = np.zeros(9)
        mujoco.mju_quat2Mat(R_ref, quat)
        b = m.body("base").id
        np.testing.assert_allclose(d.xpos[b], pos, atol=1e-6)
        np.testing.assert_allclose(d.xmat[b].reshape(3, 3), R_ref.reshape(3, 3), atol=1e-5)
        p2, R2 = mjcf.mount_pose(q6)
        np.testing.assert_allclose(np.asarray(R2, np.float64), R_ref.reshape(3, 3), atol=1e-5)
        np.testing.assert_allclose(np.asarray(p2, np.float64), pos, atol=1e-6)
    # gimbal lock: fingers pointing straight down keeps the orientation
    R = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    qt = np.zeros(4)
    mujoco.mju_mat2Quat(qt, R.ravel())
    _, R2 = mjcf.mount_pose(mjcf.mount_qpos(np.zeros(3), qt))
    np.testing.assert_allclose(np.asarray(R2), R, atol=1e-5)


def test_palm_frame():
    hand = H.paper_hand("right")
    pf = mjcf.palm_frame(hand)
    # B's frames: x distal, z volar; fingers flex toward +z
    np.testing.assert_allclose(pf["normal"], [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(pf["distal"], [1, 0, 0], atol=1e-9)
    q = np.zeros(21)
    q[[6, 10, 14, 18]] = 0.3      # index..little first knuckles flex
    moved = np.asarray(hand.fk(q).fingertips) - np.asarray(hand.fk(np.zeros(21)).fingertips)
    assert np.all(moved[1:] @ pf["normal"] > 0)


def test_bad_inputs():
    hand = H.paper_hand()
    with pytest.raises(TypeError):
        mjcf.hand_parts(object())
    with pytest.raises(ValueError, match="prefix"):
        mjcf.hand_parts(hand, prefix="a b")
    with pytest.raises(ValueError, match="timestep"):
        mjcf.hand_xml(hand, timestep=0.0)
    with pytest.raises(ValueError, match="radii"):
        mjcf.MJCFConfig(finger_radius=(0.01, -1.0, 0.01))
    parts = mjcf.hand_parts(hand, prefix="r_", mount=True)
    assert parts.site_names[0] == "r_thumb_tip" and parts.root == "r_mount"
    assert parts.joint_names[0] == "r_wrist" and len(parts.actuator_names) == 28
    # every body of the model is named (fingertips are sites, not bodies)
    m = mjcf.hand_spec(hand, prefix="r_").compile()
    assert set(mjcf.hand_parts(hand, prefix="r_").body_names) == {m.body(i).name for i in range(1, m.nbody)}
