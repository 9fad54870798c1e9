"""Grasps with both hands at once (jaxhand.planning.bimanual + the two-hand validation model of jaxhand.sim): the
model's layout and collision bits, the planned clamps against MuJoCo's own kinematics and distances, the
clamp holding a cube in MuJoCo C and MJX, and failing with either hand alone."""
import mujoco
import numpy as np
import pytest

from jaxhand.planning import bimanual
from jaxhand.world import mjcf, objects
from jaxhand import sim
from jaxhand.kinematics.hand import paper_hand

RIGHT, LEFT = paper_hand("right"), paper_hand("left")
CUBE = objects.ObjectSpec("cube", (0.05,), mass=0.12)
POS = np.array([0.32, 0.03, objects.object_rest_z(CUBE)])
YAW = 0.3


def _quat(yaw):
    return (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))


@pytest.fixture(scope="module")
def plan():
    return bimanual.plan_bimanual(RIGHT, LEFT, CUBE, POS, YAW)


@pytest.fixture(scope="module")
def validator():
    return sim.GraspValidator((RIGHT, LEFT), CUBE, POS, _quat(YAW))


def _at_grasp(v, c1):
    """MjData of the C model with both mounts at their grasp poses (fingers at q_pre), kinematics done."""
    m = v.model_c
    d = mujoco.MjData(m)
    q = np.asarray(v.initial_qpos(c1), np.float64)[0]
    for h, p in enumerate(c1.hands()):
        q[27 * h:27 * h + 6] = np.asarray(mjcf.mount_qpos(p.wrist_pos[0], p.wrist_quat[0]), np.float64)
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    return m, d


def test_two_hand_model_layout_and_collision_bits(validator):
    v = validator
    m = v.model
    names = [m.joint(i).name for i in range(m.njnt)]
    assert names[:6] == ["right_" + n for n in mjcf.MOUNT_JOINTS]
    assert names[6:27] == ["right_" + n for n in RIGHT.joint_names]
    assert names[27:33] == ["left_" + n for n in mjcf.MOUNT_JOINTS]
    assert names[33:54] == ["left_" + n for n in LEFT.joint_names]
    assert v.q_object == slice(54, 61) and m.jnt_qposadr[m.joint("object_free").id] == 54 and m.nq == 61
    assert m.nu == 2 * 28 + 3 and m.actuator(0).name == "right_mount_x" and m.actuator(28).name == "left_mount_x"
    assert v.model_c.nsensor == 2
    # which geom pairs MuJoCo may collide: right-left yes, within one hand no, each hand with the object yes
    def collide(g1, g2):
        return bool(m.geom_contype[g1] & m.geom_conaffinity[g2] or m.geom_contype[g2] & m.geom_conaffinity[g1])
    body_side = lambda g: m.body(m.geom_bodyid[g]).name.split("_")[0]  # noqa: E731
    rg = [g for g in v.hand_geoms if body_side(g) == "right"]
    lg = [g for g in v.hand_geoms if body_side(g) == "left"]
    assert len(rg) == len(lg) >= 18           # 3 palm capsules + 15 finger links
    assert all(collide(a, b) for a in rg for b in lg)
    assert not any(collide(a, b) for hg in (rg, lg) for a in hg for b in hg)
    assert all(collide(g, o) for g in rg + lg for o in v.object_geoms)
    table = m.geom("table").id
    assert not any(collide(g, table) for g in rg + lg)


def test_two_hand_model_refuses_wrong_hands_and_candidates(validator):
    with pytest.raises(ValueError, match="right hand, left hand"):
        sim.GraspValidator((LEFT, RIGHT), CUBE, POS)
    with pytest.raises(ValueError, match="one hand or two"):
        sim.GraspValidator((RIGHT, LEFT, RIGHT), CUBE, POS)
    one = sim.GraspCandidates(*(np.zeros((1, k), np.float32) + (np.eye(1, k) if k == 4 else 0)
                                for k in (3, 4, 3, 21, 21)))
    with pytest.raises(TypeError, match="BimanualCandidates"):
        validator.validate_c(one)
    with pytest.raises(ValueError, match="right hand has 1 candidates and the left 2"):
        sim.BimanualCandidates(one, sim.GraspCandidates.concatenate([one, one])).checked()
    with pytest.raises(TypeError, match="GraspCandidates"):
        sim.GraspValidator(RIGHT, CUBE, POS).validate_c(sim.BimanualCandidates(one, one))
    with pytest.raises(ValueError, match="cube"):
        bimanual.plan_bimanual(RIGHT, LEFT, objects.ObjectSpec("can", (0.03, 0.1)), POS)
    with pytest.raises(ValueError, match="right hand, left hand"):
        bimanual.plan_bimanual(LEFT, RIGHT, CUBE, POS)


def test_planned_clamp_against_mujoco_kinematics(plan, validator):
    """At a feasible clamp's grasp pose in the MuJoCo model: the right palm's volar face centre lies squeeze
    inside the cube face on the -n side, the left one's on the +n side, the palms' normals are +n / -n, and
    with equal distal offsets and thumbs the left hand's fingertips are the right's reflected through the
    cube's mid-plane (such a pair's thumbs meet: a feasible clamp staggers them)."""
    cfg = bimanual.default_config()
    half = 0.5 * CUBE.params["edge"]
    # symmetric pairs are never feasible (their thumbs meet over the cube), but their geometry is the same
    sym = np.flatnonzero(plan.table_clear & (plan.distal[:, 0] == plan.distal[:, 1])
                         & (plan.thumb[:, 0] == plan.thumb[:, 1]))
    asym = np.flatnonzero(plan.feasible & (plan.thumb[:, 0] != plan.thumb[:, 1]))
    assert sym.size and asym.size
    for j in (sym[0], asym[0]):
        m, d = _at_grasp(validator, plan.candidates[np.array([j])])
        n = plan.axis[j]
        for pre, sgn in (("right_", 1.0), ("left_", -1.0)):
            site = d.site_xpos[m.site(pre + "palm").id]
            assert np.dot(site - POS, n) == pytest.approx(-sgn * (half - cfg.squeeze), abs=1e-5)
            assert site[2] - POS[2] == pytest.approx(plan.palm_height[j], abs=1e-5)
            palm_z = d.xmat[m.body(pre + "palm").id].reshape(3, 3)[:, 2]
            assert palm_z @ n == pytest.approx(sgn, abs=1e-5)
        if j == sym[0]:
            S = np.eye(3) - 2 * np.outer(n, n)
            tips = lambda pre: np.stack([d.site_xpos[m.site(pre + s).id] for s in mjcf.FINGERTIP_SITES])  # noqa
            np.testing.assert_allclose(tips("left_"), (tips("right_") - POS) @ S + POS, atol=1e-5)


def test_table_and_hand_clearance_against_mujoco(plan, validator):
    """The planner's table check equals MuJoCo's lowest capsule point (end caps minus radius) and its hand gap
    (capsules as spheres) is within the sampling's sagitta of MuJoCo's own geom distance (mj_geomDistance)."""
    cfg = bimanual.default_config()
    rng = np.random.default_rng(0)
    rows = np.concatenate([np.flatnonzero(plan.feasible)[:3], rng.choice(len(plan.feasible), 9, replace=False)])
    for j in rows:
        m, d = _at_grasp(validator, plan.candidates[np.array([j])])
        low, right, left = np.inf, [], []
        for g in validator.hand_geoms:
            if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_CAPSULE:
                continue
            ax = d.geom_xmat[g].reshape(3, 3)[:, 2] * m.geom_size[g, 1]
            r = m.geom_size[g, 0]
            low = min(low, d.geom_xpos[g][2] - abs(ax[2]) - r)
            (right if m.body(m.geom_bodyid[g]).name.startswith("right_") else left).append(g)
        assert plan.table_clear[j] == (low >= cfg.table_z + cfg.table_clearance - 1e-6), j
        fromto = np.zeros(6)
        dist = min(mujoco.mj_geomDistance(m, d, a, b, 0.2, fromto) for a in right for b in left)
        if dist > 0:
            # the spheres lie inside the capsules, at most 0.07 radii below their surface: never closer than
            # the truth, at most 2 x 0.9 mm farther
            assert dist - 1e-6 <= plan.hand_gap[j] <= dist + 0.0018, (j, dist, plan.hand_gap[j])
        else:   # overlapping: MuJoCo measures the penetration along another direction, the sign agrees
            assert plan.hand_gap[j] < 0.0018, (j, dist, plan.hand_gap[j])


def test_clamp_holds_the_cube_and_neither_hand_alone_does(plan, validator):
    """MuJoCo C: the first feasible clamps lift and hold the cube through the six disturbances; the same
    rows with either hand parked 30 cm away lift nothing."""
    idx = np.flatnonzero(plan.feasible)[:6]
    c = plan.candidates[idx]
    res = validator.validate_c(c).numpy()
    assert res["success"].all(), res
    assert (res["lift"] > 0.09).all() and (res["displacement"] < 0.005).all()
    away = lambda p: sim.GraspCandidates(p.wrist_pos + np.array([0.0, 0.0, 0.3], np.float32), p.wrist_quat,  # noqa
                                         p.approach, p.q_pre, p.q_close)
    for alone in (sim.BimanualCandidates(c.right, away(c.left)), sim.BimanualCandidates(away(c.right), c.left)):
        r = validator.validate_c(alone).numpy()
        assert not r["success"].any() and (r["lift"] < 0.01).all()


def test_clamp_mjx_agrees_with_c(plan):
    """The two-hand model in MJX (one compile, at XLA's level 0 as tests/test_sim.py's; 2 candidates): same
    verdicts as MuJoCo C, the measures close."""
    from conftest import cheap_compiles

    v = sim.GraspValidator((RIGHT, LEFT), CUBE, POS, _quat(YAW))
    c = plan.candidates[np.flatnonzero(plan.feasible)[[0, 5]]]
    with cheap_compiles():
        rc, rm = v.validate_c(c).numpy(), v.validate_mjx(c).numpy()
    np.testing.assert_array_equal(rc["success"], rm["success"])
    assert rc["success"].all()
    np.testing.assert_allclose(rm["lift"], rc["lift"], atol=0.005)
    np.testing.assert_allclose(rm["displacement"], rc["displacement"], atol=0.002)


def test_small_cube_and_plan_order():
    """Feasible clamps come first, lower palms first among them; a 4 cm cube still has some (its hands pass
    within 2 mm of each other), and no feasible clamp lets the two hands overlap."""
    p = bimanual.plan_bimanual(RIGHT, LEFT, objects.ObjectSpec("cube", (0.04,), mass=0.05),
                               np.array([0.3, 0.0, 0.02]), 0.0)
    k = int(p.feasible.sum())
    assert 0 < k < len(p.feasible) and p.feasible[:k].all()
    assert np.all(np.diff(p.palm_height[:k]) >= 0)
    assert (p.hand_gap[:k] >= bimanual.default_config().hand_clearance).all()
    sel = p.select(p.feasible)
    assert sel.candidates.batch_size == k and sel.feasible.all()
    np.testing.assert_array_equal(np.asarray(sel.candidates.left.wrist_pos), np.asarray(p.candidates.left.wrist_pos)[:k])
    np.testing.assert_array_equal(sel.thumb, p.thumb[:k])
    with pytest.raises(ValueError, match="spacing"):
        bimanual.hand_spheres(RIGHT, np.zeros((1, 21)), np.eye(3)[None], np.zeros((1, 3)), spacing=0.0)
