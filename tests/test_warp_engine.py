"""The validation on MJX's Warp backend (engine "warp"): the same verdicts as MuJoCo's C engine on the test
cube's known grasps and failures, each candidate's deepest contact taken from Warp's shared contact list, an
overflow of either of Warp's buffers an error, the constraint-row bound that sizes one checked against MuJoCo C's
own rows, and the engine's arguments checked. The Warp rows need ``warp-lang`` (the ``warp`` extra)."""
import mujoco
import numpy as np
import pytest

from jaxhand import sim
from jaxhand.sim import schedule
from jaxhand.sim.engines import MJXEngine, constraint_rows_bound

# with test_sim.py: the session's one cube_validation (a grasp plan and its IK compile), not a second one
pytestmark = pytest.mark.xdist_group("cube_validation")


def test_engine_arguments_are_checked(cube_validation):
    vm = cube_validation["v"].vm
    with pytest.raises(ValueError, match="impl must be one of"):
        MJXEngine(vm, impl="cuda")
    with pytest.raises(ValueError, match="contacts_per_world"):
        MJXEngine(vm, impl="warp", contacts_per_world=0)
    with pytest.raises(ValueError, match="constraints_per_world"):
        MJXEngine(vm, impl="warp", constraints_per_world=0)
    with pytest.raises(ValueError, match="contacts must be"):
        constraint_rows_bound(vm.model, 0)
    assert MJXEngine(vm, impl="warp", constraints_per_world=300).constraints_per_world == 300
    assert MJXEngine(vm, impl="warp").constraints_per_world == constraint_rows_bound(vm.model, 96)
    with pytest.raises(ValueError, match="impl must be one of"):
        cube_validation["v"].run_mjx(cube_validation["batch"], impl="cuda")
    with pytest.raises(ValueError, match="'mjx', 'c', 'warp'"):
        cube_validation["v"].run(cube_validation["batch"], engine="warp_gpu")


def test_constraint_rows_bound_holds_in_mujoco_c(cube_validation):
    """MuJoCo C's own constraint rows, stepped through the known grasps (contacts, joint limits): at every step
    ``nefc <= constraint_rows_bound(m, ncon)``, and the contact rows are exactly the bound's rows per contact
    times ``ncon`` (condim 3 on the pyramidal cone: 4)."""
    v = cube_validation["v"]
    m = v.vm.model
    c, _ = schedule.sanitize(v.checked(cube_validation["batch"][np.array([0, 1])]))
    ctrl, q0, _ = v.engines["c"].inputs(c)
    ctrl, q0 = np.asarray(ctrl, np.float64), np.asarray(q0, np.float64)
    assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL and int(m.geom_condim.max()) == 3
    assert constraint_rows_bound(m, 2) - constraint_rows_bound(m, 1) == 4
    most = 0
    for b in range(2):
        d = mujoco.MjData(m)
        d.qpos[:] = q0[b]
        for t in range(ctrl.shape[1]):
            d.ctrl[:] = ctrl[b, t]
            mujoco.mj_step(m, d)
            assert d.nefc <= constraint_rows_bound(m, max(d.ncon, 1)), (b, t, d.nefc, d.ncon)
            contact_rows = np.count_nonzero(d.efc_type[:d.nefc] == mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL)
            assert contact_rows == 4 * d.ncon, (b, t)
            most = max(most, d.ncon)
    assert most >= 4                    # the grasps touched the cube: the check saw contacts


@pytest.fixture(scope="module")
def warp_and_c(cube_validation):
    pytest.importorskip("warp")
    c = cube_validation
    v = sim.GraspValidator(c["hand"], c["spec"])
    batch = c["batch"][np.array([0, 1, 2, 4])]         # pinch, power, empty-handed lift, through the table
    rec_w, res_w = v.run(batch, "warp")
    rec_c, res_c = v.run(batch, "c")
    return v, batch, (rec_w, res_w.numpy()), (rec_c, res_c.numpy())


def test_warp_verdicts_equal_the_c_engine(warp_and_c):
    _, _, (rec_w, res_w), (rec_c, res_c) = warp_and_c
    np.testing.assert_array_equal(res_w["success"], res_c["success"])
    np.testing.assert_array_equal(res_w["success"], [True, True, False, False])
    for k in ("lift", "displacement"):
        np.testing.assert_allclose(res_w[k], res_c[k], atol=2e-3, err_msg=k)
    # the hand-object penetration comes from this row's own contacts: the empty lift has none, the grasps
    # sink a few millimetres as in C (whose contact sensor measures the same depth)
    np.testing.assert_allclose(res_w["penetration"], res_c["penetration"], atol=1e-3)
    assert res_w["penetration"][2] == 0.0
    assert not np.asarray(rec_w["contact_overflow"]).any()
    assert not np.asarray(rec_w["constraint_overflow"]).any()


@pytest.mark.parametrize("field, size", [("contacts_per_world", 1), ("constraints_per_world", 8)])
def test_warp_overflow_is_an_error(warp_and_c, field, size):
    """Too few contact slots or constraint rows per candidate: run raises, naming the field that sizes them."""
    v, batch, _, _ = warp_and_c
    small = sim.GraspValidator(v.hand, v.spec)
    small.engines["warp"] = MJXEngine(small.vm, impl="warp", **{field: size})
    with pytest.raises(RuntimeError, match=field):
        small.run(batch[np.array([0, 1])], "warp")


def test_robust_validator_on_warp_equals_c(cube_validation, cube_hypotheses):
    """K hypotheses on Warp (``RobustValidator.validate(engine="warp")``): the per-row mass, friction, pose and
    disturbance reach Warp's kernels, so the verdicts and measures follow each row's hypothesis as the C engine's
    per-hypothesis models do."""
    pytest.importorskip("warp")
    c = cube_validation
    rv = sim.RobustValidator(c["hand"], cube_hypotheses)
    batch = c["batch"][np.array([0, 1, 2])]
    res_w = rv.validate(batch, engine="warp").numpy()
    res_c = rv.validate_c(batch, nthread=2).numpy()
    assert res_w["success"].shape == (2, 3)
    np.testing.assert_array_equal(res_w["success"], res_c["success"])
    for k in ("lift", "displacement", "penetration"):
        np.testing.assert_allclose(res_w[k], res_c[k], atol=2e-3, err_msg=k)
