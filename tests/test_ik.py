"""jaxhand.kinematics.ik: batched multi-seed LM fingertip IK (targets from FK of random in-limit poses)."""
import numpy as np
import jax
import jax.numpy as jnp
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from jaxhand.kinematics import ik
from jaxhand.kinematics.hand import paper_hand

# one worker: the module's fixtures (the coupled solves) are computed once, not once per worker
pytestmark = [pytest.mark.xdist_group("coupled_ik"),
              pytest.mark.cheap_compiles]      # the solves' compiles, not their runs, are the module's time

B, S, IT = 64, 8, 30


def eq1(theta, d, a, alpha):
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d],
                     [0, 0, 0, 1.0]])


def ref_tip_frames(hand, q):
    """float64 NumPy fingertip frames [B, 5, 4, 4] from the D-H tables (eq. (1))."""
    f64 = lambda x: np.asarray(x, np.float64)
    w, F = hand.wrist, hand.fingers
    out = np.zeros((len(q), 5, 4, 4))
    for b in range(len(q)):
        palm = f64(hand.mount) @ f64(w.base) @ eq1(q[b, 0], 0, 0, 0) @ f64(w.tool)
        for f in range(5):
            T = palm @ f64(F.base)[f]
            for k in range(4):
                T = T @ eq1(q[b, 1 + 4 * f + k], f64(F.d)[f, k], f64(F.a)[f, k], f64(F.alpha)[f, k])
            out[b, f] = T @ f64(F.tool)[f]
    return out


def ref_tips(hand, q):
    """float64 NumPy fingertips from the D-H tables (eq. (1))."""
    return ref_tip_frames(hand, q)[..., :3, 3]


def ref_tips_fast(hand, q):
    """Vectorized float64 fingertips (same D-H product as ref_tips, batched over poses)."""
    f64 = lambda x: np.asarray(x, np.float64)

    def dh(th, d, a, al):
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
        z, o = np.zeros_like(ct), np.ones_like(ct)
        return np.stack([np.stack([ct, -st * ca, st * sa, a * ct + z], -1), np.stack([st, ct * ca, -ct * sa, a * st], -1),
                         np.stack([z, sa + z, ca + z, d + z], -1), np.stack([z, z, z, o], -1)], -2)

    w, F = hand.wrist, hand.fingers
    palm = f64(hand.mount) @ f64(w.base) @ dh(q[:, 0], 0.0, 0.0, 0.0) @ f64(w.tool)
    out = []
    for f in range(5):
        T = palm @ f64(F.base)[f]
        for k in range(4):
            T = T @ dh(q[:, 1 + 4 * f + k], f64(F.d)[f, k], f64(F.a)[f, k], f64(F.alpha)[f, k])
        out.append((T @ f64(F.tool)[f])[:, :3, 3])
    return np.stack(out, 1)


@pytest.fixture(scope="module")
def hand():
    return paper_hand("right")


def rand_q(hand, rng, n, wrist=0.0):
    lo, hi = np.asarray(hand.lower, np.float64), np.asarray(hand.upper, np.float64)
    q = lo + (hi - lo) * rng.random((n, 21))
    if wrist is not None:
        q[:, 0] = wrist
    return q


def check_limits(hand, q):
    q = np.asarray(q)
    assert np.all(np.isfinite(q))
    assert np.all(q >= np.asarray(hand.lower)) and np.all(q <= np.asarray(hand.upper))


def test_halton_radical_inverse():
    h = ik.halton(6, 3)
    np.testing.assert_allclose(h[:, 0], [1 / 2, 1 / 4, 3 / 4, 1 / 8, 5 / 8, 3 / 8])
    np.testing.assert_allclose(h[:, 1], [1 / 3, 2 / 3, 1 / 9, 4 / 9, 7 / 9, 2 / 9])
    np.testing.assert_allclose(h[:, 2], [1 / 5, 2 / 5, 3 / 5, 4 / 5, 1 / 25, 6 / 25])
    with pytest.raises(ValueError):
        ik.halton(3, 40)


def test_reachable_targets_solved(hand):
    rng = np.random.default_rng(0)
    q = rand_q(hand, rng, B)
    targets = ref_tips(hand, q)
    res = ik.solve(hand, jnp.asarray(targets, jnp.float32), jax.random.key(0), wrist_target=0.0, num_seeds=S,
                   max_iters=IT)
    assert res.q.shape == (B, 21) and res.error.shape == (B,) and res.success.shape == (B,)
    check_limits(hand, res.q)
    assert np.mean(np.asarray(res.success)) >= 0.99
    # The reported error is the true largest fingertip distance (float64 reference FK of the returned q).
    err = np.linalg.norm(ref_tips(hand, np.asarray(res.q, np.float64)) - targets, axis=-1).max(-1)
    np.testing.assert_allclose(np.asarray(res.error), err, atol=2e-6)
    assert np.all(np.asarray(res.success) == (err < 1e-3))
    assert np.all(np.asarray(res.q)[:, 0] == 0)
    assert np.all(np.asarray(res.iterations) <= IT) and np.all(np.asarray(res.iterations) >= 0)


def test_unreachable_targets_closest_pose_no_nan(hand):
    rng = np.random.default_rng(1)
    targets = ref_tips(hand, rand_q(hand, rng, B))
    targets[:8] += np.array([0.5, 0.0, 0.0])            # 50 cm beyond the hand: unreachable
    targets[8:16, 1] = np.array([0.0, 0.0, -0.3])        # index tip 30 cm behind the hand
    res = ik.solve(hand, jnp.asarray(targets, jnp.float32), jax.random.key(1), wrist_target=0.0, num_seeds=S,
                   max_iters=IT)
    check_limits(hand, res.q)
    assert not np.any(np.asarray(res.success[:16]))
    assert np.all(np.isfinite(np.asarray(res.error)))
    # Closest pose: no better than the best of 20k random in-limit poses (brute force, NumPy reference FK).
    fe = np.asarray(res.finger_error)
    cloud = ref_tips_fast(hand, rand_q(hand, rng, 20000))                   # [N, 5, 3]
    for b in range(16):
        brute = np.linalg.norm(cloud - targets[b][None], axis=-1).min(0)     # [5]
        assert np.all(fe[b] <= brute + 1e-5), (b, fe[b], brute)
    assert np.mean(np.asarray(res.success[16:])) >= 0.95


def test_finger_subset_wrist_target_and_batch_equals_single(hand):
    rng = np.random.default_rng(2)
    q = rand_q(hand, rng, B, wrist=0.4)
    targets = ref_tips(hand, q)
    targets[:, 2:] = np.nan                               # middle..little not asked for
    key = jax.random.key(2)
    res = ik.solve(hand, jnp.asarray(targets, jnp.float32), key, fingers=["thumb", "index"], wrist_target=0.4,
                   num_seeds=S, max_iters=IT)
    check_limits(hand, res.q)
    assert np.mean(np.asarray(res.success)) >= 0.99
    np.testing.assert_allclose(np.asarray(res.q)[:, 0], 0.4, atol=1e-7)
    assert np.all(np.asarray(res.q)[:, 9:] == 0.0)        # unselected fingers at the (clipped) zero pose
    assert np.all(np.asarray(res.finger_error)[:, 2:] == 0)
    # Mask given as a bool array gives the same answer.
    m = np.array([True, True, False, False, False])
    res2 = ik.solve(hand, jnp.asarray(targets, jnp.float32), key, fingers=m, wrist_target=0.4, num_seeds=S,
                    max_iters=IT)
    np.testing.assert_allclose(np.asarray(res2.q), np.asarray(res.q), atol=0)
    # Each target alone equals its row of the batch (same key): rows padded into a batch of B copies.
    for b in (0, 5):
        one = np.repeat(targets[b:b + 1], B, axis=0)
        r1 = ik.solve(hand, jnp.asarray(one, jnp.float32), key, fingers=m, wrist_target=0.4, num_seeds=S,
                      max_iters=IT)
        np.testing.assert_allclose(np.asarray(r1.q)[0], np.asarray(res.q)[b], atol=1e-6)
        assert float(r1.error[0]) == pytest.approx(float(res.error[b]), abs=1e-7)


def test_generic_dh_path_matches_closed_form(hand):
    rng = np.random.default_rng(3)
    targets = jnp.asarray(ref_tips(hand, rand_q(hand, rng, B)), jnp.float32)
    a = ik.solve(hand, targets, jax.random.key(3), wrist_target=0.0, num_seeds=S, max_iters=IT)
    b = ik.solve(hand, targets, jax.random.key(3), wrist_target=0.0, num_seeds=S, max_iters=IT,
                 use_closed_form=False)
    assert np.mean(np.asarray(b.success)) >= 0.99
    np.testing.assert_allclose(np.asarray(a.error), np.asarray(b.error), atol=2e-4)


def test_tip_directions(hand):
    rng = np.random.default_rng(6)
    q = rand_q(hand, rng, B)
    out = hand.fk(jnp.asarray(q, jnp.float32))
    targets, dirs = out.fingertips, out.tips[..., :3, 0]
    res = ik.solve(hand, targets, jax.random.key(6), wrist_target=0.0, tip_directions=dirs, num_seeds=S,
                   max_iters=IT)
    check_limits(hand, res.q)
    assert np.mean(np.asarray(res.success)) >= 0.99
    # The reported angle is the true one, and consistent position + direction targets are met.
    xa = np.asarray(ref_tips_frames_x(hand, np.asarray(res.q, np.float64)))
    ang = np.arccos(np.clip((xa * np.asarray(dirs)).sum(-1), -1, 1))
    np.testing.assert_allclose(np.asarray(res.direction_error), ang, atol=2e-3)
    assert np.median(ang) < 0.02
    plain = ik.solve(hand, targets, jax.random.key(6), wrist_target=0.0, num_seeds=S, max_iters=IT)
    assert np.all(np.asarray(plain.direction_error) == 0)
    xp = np.asarray(ref_tips_frames_x(hand, np.asarray(plain.q, np.float64)))
    assert np.mean(np.arccos(np.clip((xp * np.asarray(dirs)).sum(-1), -1, 1))) > np.mean(ang) + 0.05


def ref_tips_frames_x(hand, q):
    """x axis of every fingertip frame, float64 NumPy (eq. (1) products)."""
    return ref_tip_frames(hand, q)[..., :3, 0]


# ------------------------------------------------------------------------------------------------------------
# The coupled 21-joint solve (the default, wrist_target=None). One batch shape (NC rows) where possible: each
# new shape is one more compile of the coupled solver.
NC = 256


@pytest.fixture(scope="module")
def coupled_case(hand):
    """NC targets from FK of random in-limit 21-DOF poses (wrist included) and their default solve."""
    rng = np.random.default_rng(40)
    q = rand_q(hand, rng, NC, wrist=None)
    targets = ref_tips(hand, q)
    res = ik.solve(hand, jnp.asarray(targets, jnp.float32), jax.random.key(4))
    return q, targets, res


def test_coupled_default_success_and_limits(hand, coupled_case):
    q, targets, res = coupled_case
    check_limits(hand, res.q)
    # >= 99.5% within 1 mm (the bar) on poses that use the wrist's whole range.
    assert np.ptp(q[:, 0]) > 1.5
    assert np.mean(np.asarray(res.success)) >= 0.995
    # The reported error is the true largest fingertip distance (float64 reference FK of the returned q).
    err = np.linalg.norm(ref_tips(hand, np.asarray(res.q, np.float64)) - targets, axis=-1).max(-1)
    np.testing.assert_allclose(np.asarray(res.error), err, atol=2e-6)
    assert np.all(np.asarray(res.success) == (np.asarray(res.error) < 1e-3))
    assert np.all(np.asarray(res.iterations) >= 0)
    # The wrist was solved: it moved away from 0 and follows the poses' wrists.
    assert np.corrcoef(np.asarray(res.q)[:, 0], q[:, 0])[0, 1] > 0.9


def test_default_means_all_21_joints(hand, coupled_case):
    """wrist_target=None (the default) is the coupled solve (free_wrist=True); a wrist_target holds the wrist."""
    _, targets, a = coupled_case
    t = jnp.asarray(targets, jnp.float32)
    key = jax.random.key(4)
    b = ik.solve(hand, t, key, free_wrist=True)
    np.testing.assert_array_equal(np.asarray(a.q), np.asarray(b.q))
    # the held wrist on the first B targets (B rows: the held-wrist tests' compile, not another one)
    held = ik.solve(hand, t[:B], key, wrist_target=0.0)
    old = ik.solve(hand, t[:B], key, free_wrist=False)       # the pre-issue-30 default: wrist held at 0
    np.testing.assert_array_equal(np.asarray(held.q), np.asarray(old.q))
    assert np.all(np.asarray(held.q)[:, 0] == 0)
    assert np.mean(np.asarray(a.success)[:B]) > np.mean(np.asarray(held.success))


def test_coupled_batch_equals_one_by_one(hand, coupled_case):
    """Each row's answer depends on that row only (same key): a row alone (padded to the batch's shape with
    copies of itself, so the same compiled code runs) equals its row of the batch, and rows of the batch do not
    change when others become unreachable (which sends them through the multi-start phase)."""
    q, targets, res = coupled_case
    key = jax.random.key(4)
    worst = int(np.argmax(np.asarray(res.iterations)))         # a row that needed the multi-start phase
    assert int(res.iterations[worst]) > ik._PHASES[0][1] + ik._PHASES[1][1]
    for b in (0, 7, worst):
        one = ik.solve(hand, jnp.asarray(np.repeat(targets[b:b + 1], NC, 0), jnp.float32), key)
        np.testing.assert_allclose(np.asarray(one.q)[0], np.asarray(res.q)[b], atol=1e-6)
        assert int(one.iterations[0]) == int(res.iterations[b])
    far = targets.copy()
    far[1::2] += 0.5                                          # half the rows unreachable, interleaved
    r2 = ik.solve(hand, jnp.asarray(far, jnp.float32), key)
    assert not np.any(np.asarray(r2.success[1::2]))
    np.testing.assert_allclose(np.asarray(r2.q)[0::2], np.asarray(res.q)[0::2], atol=1e-6)


def test_coupled_unreachable_flagged_finite(hand):
    rng = np.random.default_rng(41)
    targets = ref_tips(hand, rand_q(hand, rng, NC, wrist=None))
    targets[:6] += np.array([0.5, 0.0, 0.0])                  # 50 cm beyond the hand
    targets[6:10, 2] = np.array([0.0, 0.0, -0.3])              # middle tip 30 cm behind the wrist
    targets[10:12, 0] = targets[10:12, 4]                       # thumb and little tip at one point
    res = ik.solve(hand, jnp.asarray(targets, jnp.float32), jax.random.key(41))
    check_limits(hand, res.q)
    assert not np.any(np.asarray(res.success[:10]))
    assert np.all(np.isfinite(np.asarray(res.error))) and np.all(np.isfinite(np.asarray(res.finger_error)))
    # Targets beyond the hand: the closest pose found is no worse (sum of squared distances, the objective) than
    # the best of 20k random in-limit 21-DOF poses. (For a tip asked to lie behind the wrist, rows 6-9, LM from 8
    # starts can end in a worse local minimum than such a cloud; those rows are only required to be flagged.)
    fe = np.asarray(res.finger_error, np.float64)
    cloud = ref_tips_fast(hand, rand_q(hand, rng, 20000, wrist=None))                     # [N, 5, 3]
    for b in range(6):
        brute = (np.linalg.norm(cloud - targets[b][None], axis=-1) ** 2).sum(-1).min()
        assert (fe[b] ** 2).sum() <= brute + 1e-6, (b, (fe[b] ** 2).sum(), brute)


def test_coupled_mixed_finger_masks(hand, coupled_case):
    q, targets, _ = coupled_case
    rng = np.random.default_rng(42)
    m = rng.random((NC, 5)) < 0.6
    m[0] = False                                              # a row with no finger asked for
    t = targets.copy()
    t[~m] = np.nan                                            # unselected rows may hold anything
    res = ik.solve(hand, jnp.asarray(t, jnp.float32), jax.random.key(42), fingers=m)
    check_limits(hand, res.q)
    assert np.mean(np.asarray(res.success)) >= 0.995
    qf = np.asarray(res.q)[:, 1:].reshape(NC, 5, 4)
    assert np.all(qf[~m] == 0.0)                               # unselected fingers at the (clipped) zero pose
    assert np.all(np.asarray(res.finger_error)[~m] == 0)
    assert bool(res.success[0]) and float(res.error[0]) == 0.0


def test_coupled_tip_directions(hand):
    rng = np.random.default_rng(43)
    q = rand_q(hand, rng, NC, wrist=None)
    out = hand.fk(jnp.asarray(q, jnp.float32))
    targets, dirs = out.fingertips, out.tips[..., :3, 0]
    res = ik.solve(hand, targets, jax.random.key(43), tip_directions=dirs)
    check_limits(hand, res.q)
    assert np.mean(np.asarray(res.success)) >= 0.99
    xa = ref_tips_frames_x(hand, np.asarray(res.q, np.float64))
    ang = np.arccos(np.clip((xa * np.asarray(dirs)).sum(-1), -1, 1))
    np.testing.assert_allclose(np.asarray(res.direction_error), ang, atol=2e-3)
    assert np.median(ang) < 0.02
    plain = ik.solve(hand, targets, jax.random.key(43))
    xp = ref_tips_frames_x(hand, np.asarray(plain.q, np.float64))
    assert np.mean(np.arccos(np.clip((xp * np.asarray(dirs)).sum(-1), -1, 1))) > np.mean(ang) + 0.05


def test_coupled_fk_agrees_with_mujoco(hand, coupled_case):
    """The solved poses put MuJoCo's fingertip sites (mj_kinematics of the project's MJCF hand, an independent
    implementation of the kinematics) on the targets."""
    import mujoco
    from jaxhand.world import mjcf

    _, targets, res = coupled_case
    model = mjcf.hand_spec(hand).compile()
    assert [model.joint(i).name for i in range(model.njnt)] == list(hand.joint_names)
    data = mujoco.MjData(model)
    sites = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"{f}_tip") for f in hand.finger_names]
    qs = np.asarray(res.q, np.float64)
    ok = np.asarray(res.success)
    for b in range(0, NC, 4):
        data.qpos[:] = qs[b]
        mujoco.mj_kinematics(model, data)
        d = np.linalg.norm(data.site_xpos[sites] - targets[b], axis=-1).max()
        assert abs(d - float(res.error[b])) < 1e-5, (b, d, float(res.error[b]))
        assert (d < 1e-3) == ok[b]


def test_coupled_kernels_take_the_same_steps():
    """The coupled LM kernels are one Gauss-Newton iteration in different arithmetic ('world': fingertips composed
    into the parent frame, a Cholesky per finger block; 'local': residuals in each finger's own frame, the targets
    riding the wrist, an LDL^T per block; 'planar': a scalar and a 2x2 solve in each flexion plane): in float64
    their iterates agree after 6 iterations, with finger masks, tip directions and the generic D-H form."""
    with jax.enable_x64(True):
        hand64 = paper_hand("right", dtype=jnp.float64)
        rng = np.random.default_rng(44)
        R = 48
        out = hand64.fk(jnp.asarray(rand_q(hand64, rng, R, wrist=None)))
        T = lambda x: jnp.moveaxis(x, 0, -1)[:, None]                                   # [R, 5] -> [5, 1, R]
        tgt = tuple(T(out.fingertips[..., k]) for k in range(3))
        dirs = tuple(T(out.tips[..., k, 0]) for k in range(3))
        mask = T(jnp.asarray(rng.random((R, 5)) < 0.7))
        q0 = jnp.broadcast_to(((hand64.lower + hand64.upper) / 2)[:, None], (21, R))
        qw0, qf0 = q0[:1], tuple(q0[1 + i::4][:, None] for i in range(4))

        def run(kernel, d):
            consts = kernel.prep(tgt, mask, d)
            st = kernel.init(consts, qw0, qf0)
            for _ in range(6):
                st = kernel.step(consts, st, jnp.ones((R,), bool))
            return np.concatenate([np.asarray(st["qw"])] + [np.asarray(x).reshape(5, R) for x in st["qf"]])

        for planar in (True, False):
            for d in (None, dirs):
                ref = run(ik._kernel_world(hand64, planar, 0.01, 1e-3), d)
                assert np.ptp(ref) > 0.5                                                   # the joints moved
                np.testing.assert_allclose(run(ik._kernel_local(hand64, planar, 0.01, 1e-3), d), ref, atol=1e-9)
        ref = run(ik._kernel_world(hand64, True, 0.0, 1e-3), None)
        np.testing.assert_allclose(run(ik._kernel_planar(hand64, 1e-3), None), ref, atol=1e-9)


def test_coupled_lanes_and_first_implementation(hand, coupled_case):
    """Few lanes (targets leave them when done and waiting ones move in: several refills per phase) give each
    target the iterations and pose of the default; the first implementation (coupled_impl='world', in chunks)
    meets the same bar. Bad settings are refused."""
    _, targets, res = coupled_case
    t = jnp.asarray(targets, jnp.float32)
    key = jax.random.key(4)
    few = ik.solve(hand, t, key, coupled_lanes=64)             # phase 1: 64 slots for 256 targets; 3: 8 x 8 starts
    same = np.asarray(few.iterations) == np.asarray(res.iterations)
    assert np.mean(same) >= 0.99
    np.testing.assert_allclose(np.asarray(few.q)[same], np.asarray(res.q)[same], atol=1e-4)
    first = ik.solve(hand, t, key, coupled_impl="world", coupled_lanes=0)
    check_limits(hand, first.q)
    assert np.mean(np.asarray(first.success)) >= 0.995
    with pytest.raises(ValueError, match="coupled_impl"):
        ik.solve(hand, t[:2], key, coupled_impl="fast")
    with pytest.raises(ValueError, match="tip_directions"):
        ik.solve(hand, t[:2], key, coupled_impl="planar", tip_directions=jnp.ones((2, 5, 3)))
    with pytest.raises(ValueError, match="coupled_lanes"):
        ik.solve(hand, t[:2], key, coupled_lanes=-1)


def test_lanes_default_follows_the_targets_device(hand):
    """``coupled_lanes=None``: 256 lanes for targets on a CPU, chunks (0) on an accelerator, read from the
    targets' own device (a CPU solve on a GPU machine gets the CPU default), JAX's default backend under a
    trace; an explicit value is kept."""
    from jaxhand.kinematics.ik import _coupled_settings, _platform_of

    def lanes(platform, given=None):
        return _coupled_settings(hand, "auto", given, 0.25, True, False, platform)[1]

    assert (lanes("cpu"), lanes("gpu"), lanes("tpu"), lanes("gpu", 64)) == (256, 0, 0, 64)
    x = jax.device_put(jnp.zeros((2, 5, 3)), jax.devices("cpu")[0])
    assert _platform_of(x) == "cpu" and _platform_of(np.zeros(3)) == jax.default_backend()
    seen = []
    jax.jit(lambda y: seen.append(_platform_of(y)) or y)(x)
    assert seen == [jax.default_backend()]


@settings(max_examples=6, deadline=None)
@given(hnp.arrays(np.float64, (4, 5, 3), elements=st.floats(-0.25, 0.25)))
def test_coupled_any_finite_targets_property(hand, pts):
    """Any finite targets (reachable or not, around the hand): q finite and within the limits, the reported error
    is the true largest fingertip distance, success is exactly error < tol. Rows tiled to the NC batch shape (one
    compile)."""
    targets = np.tile(pts + np.array([0.12, 0.0, 0.0]), (NC // 4, 1, 1))
    res = ik.solve(hand, jnp.asarray(targets, jnp.float32), jax.random.key(7))
    check_limits(hand, res.q)
    err = np.linalg.norm(ref_tips(hand, np.asarray(res.q[:4], np.float64)) - targets[:4], axis=-1).max(-1)
    np.testing.assert_allclose(np.asarray(res.error[:4]), err, atol=2e-6)
    assert np.all(np.asarray(res.success) == (np.asarray(res.error) < 1e-3))
    np.testing.assert_allclose(np.asarray(res.q[:4]), np.asarray(res.q[4:8]), atol=1e-6)   # tiled rows agree


def test_under_jit(hand):
    rng = np.random.default_rng(5)
    targets = jnp.asarray(ref_tips(hand, rand_q(hand, rng, B)), jnp.float32)
    f = jax.jit(lambda t, k: ik.solve(hand, t, k, wrist_target=0.0, num_seeds=S, max_iters=IT))
    res = f(targets, jax.random.key(5))
    ref = ik.solve(hand, targets, jax.random.key(5), wrist_target=0.0, num_seeds=S, max_iters=IT)
    np.testing.assert_allclose(np.asarray(res.q), np.asarray(ref.q), atol=1e-6)


def test_bad_input(hand):
    key = jax.random.key(0)
    with pytest.raises(ValueError, match=r"\[B, 5, 3\]"):
        ik.solve(hand, jnp.zeros((4, 4, 3)), key)
    t = np.zeros((2, 5, 3), np.float32)
    t[1, 3, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ik.solve(hand, t, key)
    with pytest.raises(TypeError, match="float"):
        ik.solve(hand, np.zeros((2, 5, 3), np.int32), key)
    with pytest.raises(ValueError, match="finger"):
        ik.solve(hand, jnp.zeros((2, 5, 3)), key, fingers=["pinky"])
    with pytest.raises(ValueError, match="mask"):
        ik.solve(hand, jnp.zeros((2, 5, 3)), key, fingers=np.ones(4, bool))
