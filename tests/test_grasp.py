"""jaxhand.planning.grasp: candidates around an object. References: MuJoCo's kinematics of the mounted hand (float64)
for where the fingertips really are, the object geometry written here, and the MuJoCo C engine (no MJX
compile in this file) for whether planned grasps hold."""
import dataclasses

import mujoco
import numpy as np
import pytest

from jaxhand.planning import grasp
from jaxhand.world import objects
from jaxhand import sim
from jaxhand.kinematics import hand as H
from jaxhand.world import mjcf

_CACHE = {}


def _cube_plan():
    if "cube" not in _CACHE:
        hand = H.paper_hand()
        spec = objects.ObjectSpec("cube", (0.05,), mass=0.1)
        pos = np.array([0.02, -0.01, objects.object_rest_z(spec)])
        _CACHE["cube"] = (hand, spec, pos, grasp.plan_grasps(hand, spec, pos, yaw=0.3))
    return _CACHE["cube"]


def _mounted_tips(hand, cands):
    """World fingertip sites from MuJoCo kinematics of the mounted hand at the closing / pre-shape targets."""
    m = mjcf.mounted_hand_spec(hand).compile()
    d = mujoco.MjData(m)
    q6 = np.asarray(mjcf.mount_qpos(cands.wrist_pos, cands.wrist_quat), np.float64)
    out = {}
    for name in ("q_close", "q_pre"):
        q = np.asarray(getattr(cands, name), np.float64)
        tips = []
        for i in range(q.shape[0]):
            d.qpos[:6], d.qpos[6:] = q6[i], q[i]
            mujoco.mj_kinematics(m, d)
            tips.append(np.stack([d.site(s).xpos.copy() for s in mjcf.FINGERTIP_SITES]))
        out[name] = np.stack(tips)
    return out


def test_cube_plan_geometry():
    hand, spec, pos, plan = _cube_plan()
    c = plan.candidates
    N = c.batch_size
    assert N == 4 * 2 + 4 * 2 * 2          # top: 4 face axes x 2 pre-shapes; side: 4 sides x 2 rolls x 2
    top = plan.approach_kind == "top"
    assert plan.feasible[top].all(), plan.ik_error[top]
    R = np.zeros((N, 9))
    for i in range(N):
        mujoco.mju_quat2Mat(R[i], np.asarray(c.wrist_quat[i], np.float64))
    R = R.reshape(N, 3, 3)
    # palm normal (hand z) along the approach; top approach straight down
    np.testing.assert_allclose(R[:, :, 2], np.asarray(c.approach), atol=1e-5)
    np.testing.assert_allclose(np.asarray(c.approach)[top], np.tile([0, 0, -1.0], (top.sum(), 1)), atol=1e-6)
    # distal (hand x) along a cube face normal: the yaw of the cube plus a multiple of 90 degrees
    ang = np.arctan2(R[top, 1, 0], R[top, 0, 0]) - 0.3
    np.testing.assert_allclose(np.cos(4 * ang), 1.0, atol=1e-5)
    # joint limits
    for name in ("q_pre", "q_close"):
        q = np.asarray(getattr(c, name))
        assert (q >= np.asarray(hand.lower) - 1e-6).all() and (q <= np.asarray(hand.upper) + 1e-6).all()
    # fingertips where the plan says (MuJoCo kinematics), for the feasible candidates
    tips = _mounted_tips(hand, c)
    f = plan.feasible
    used = np.isfinite(plan.fingertip_targets[..., 0])
    # closing tips: on target off the grasp axis; along it, at most squeeze - min_squeeze short (or past)
    cfg = grasp.default_config()
    Rw = np.zeros((N, 9))
    for i in range(N):
        mujoco.mju_quat2Mat(Rw[i], np.asarray(c.wrist_quat[i], np.float64))
    g = Rw.reshape(N, 3, 3)[:, :, 0]                                 # grasp axis = hand x in the world
    d = tips["q_close"] - np.nan_to_num(plan.fingertip_targets)
    ax = np.einsum("nfi,ni->nf", d, g)
    perp = np.linalg.norm(d - ax[..., None] * g[:, None, :], axis=-1)
    eff = np.sqrt(perp ** 2 + np.maximum(np.abs(ax) - (cfg.squeeze - cfg.min_squeeze), 0) ** 2)
    assert (eff[f][used[f]] <= cfg.max_ik_error + 1e-4).all()
    # closing tips squeeze into the cube, pre-shape tips are outside it (cube frame: yaw 0.3 about z)
    cz, sz = np.cos(0.3), np.sin(0.3)
    Rc = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    half = 0.025
    for name, inside in (("q_close", True), ("q_pre", False)):
        loc = (tips[name] - pos) @ Rc              # [N, 5, 3] in the cube frame
        ax_dist = np.abs(loc[..., :2]).max(-1)
        sel = f[:, None] & used
        if inside:
            assert (ax_dist[sel] < half).all()
        else:
            assert (ax_dist[sel] > half).all()


def test_left_hand_plans_as_the_mirror_image_and_holds_in_mujoco_c():
    """A left hand's plan (the right hand's on the mirrored cube, mirrored back): MuJoCo's kinematics of the
    mounted LEFT hand put its closing fingertips on the planned targets, the targets are the mirror image of
    the right plan's on the mirrored cube, and the same top grasps hold the cube in MuJoCo C."""
    _, spec, pos, right = _cube_plan()
    left_hand = H.paper_hand("left")
    plan = grasp.plan_grasps(left_hand, spec, pos * [1, -1, 1], yaw=-0.3)   # the mirror of the cached scene
    np.testing.assert_array_equal(plan.feasible, right.feasible)
    W = np.diag([1.0, -1.0, 1.0])
    np.testing.assert_allclose(np.nan_to_num(plan.fingertip_targets), np.nan_to_num(right.fingertip_targets) @ W,
                               atol=1e-6)
    tips = _mounted_tips(left_hand, plan.candidates)["q_close"]
    used = np.isfinite(plan.fingertip_targets[..., 0]) & plan.feasible[:, None]
    cfg = grasp.default_config()
    miss = np.linalg.norm(tips - np.nan_to_num(plan.fingertip_targets), axis=-1)[used]
    assert (miss <= cfg.max_ik_error + cfg.squeeze).all(), miss.max()
    q = np.asarray(plan.candidates.q_close)
    assert (q >= np.asarray(left_hand.lower) - 1e-6).all() and (q <= np.asarray(left_hand.upper) + 1e-6).all()
    top = np.flatnonzero(plan.approach_kind == "top")
    res = sim.GraspValidator(left_hand, spec, object_pos=pos * [1, -1, 1], object_quat=(np.cos(-0.15), 0, 0,
                             np.sin(-0.15))).validate_c(plan.candidates[top], nthread=2).numpy()
    assert res["success"].all(), res["success"]
    shifted = left_hand.replace(mount=np.eye(4) + np.eye(4, k=3) * 0.01)   # not the right hand's mirror image
    with pytest.raises(ValueError, match="mirror image"):
        grasp.plan_grasps(shifted, spec, pos)


def test_mirrored_quaternion_matches_mujoco():
    """grasp._mirrored_quat (used to mirror a plan for the left hand) is M R M, M = diag(1, -1, 1), by MuJoCo's
    mju_quat2Mat on random unit quaternions (float64), and a proper rotation again."""
    q = np.random.default_rng(11).normal(size=(64, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    M = np.diag([1.0, -1.0, 1.0])
    for qi, mi in zip(q, grasp._mirrored_quat(q)):
        R, Rm = np.zeros(9), np.zeros(9)
        mujoco.mju_quat2Mat(R, qi)
        mujoco.mju_quat2Mat(Rm, mi)
        np.testing.assert_allclose(Rm.reshape(3, 3), M @ R.reshape(3, 3) @ M, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(grasp._mirrored_quat(q), axis=1), 1.0, atol=1e-12)


def test_feasible_plans_clear_the_table():
    hand, spec, pos, plan = _cube_plan()
    v = sim.GraspValidator(hand, spec, object_pos=pos)
    c = plan.candidates
    q6 = np.asarray(mjcf.mount_qpos(c.wrist_pos, c.wrist_quat))
    for name in ("q_pre", "q_close"):
        q = np.concatenate([q6, np.asarray(getattr(c, name)), np.zeros((c.batch_size, 7))], 1)
        low = np.asarray(v.hand_lowest_z(q))
        assert (low[plan.feasible] >= grasp.default_config().table_clearance - 1e-4).all()


@pytest.mark.parametrize("kind", ["cube", "cup"])
def test_planned_grasps_hold_in_mujoco_c(kind):
    hand = H.paper_hand()
    if kind == "cube":
        hand, spec, pos, plan = _cube_plan()
    else:
        spec = objects.sample_object(kind, np.random.default_rng(0))
        pos = np.array([0.0, 0.05, objects.object_rest_z(spec)])
        # 4 directions: 24 candidates like the cube's plan, so the IK compiled for it is reused
        plan = grasp.plan_grasps(hand, spec, pos, config=grasp.GraspConfig(yaw_samples=4))
    v = sim.GraspValidator(hand, spec, object_pos=pos)
    res = v.validate_c(plan.candidates, nthread=2).numpy()
    # the planner's output holds the object for some candidates, and nothing unstable comes out
    assert res["success"].any(), kind
    assert not res["unstable"].any()
    if kind == "cube":
        top = plan.approach_kind == "top"
        assert res["success"][top].all()          # top grasps of the cube: the paper's Figure 9 case


def test_grasp_frames_and_config():
    spec = objects.ObjectSpec("cup", (0.03, 0.04, 0.08), mass=0.2)
    fr = grasp.grasp_frames(spec, (0.0, 0.0, 0.04), config=grasp.GraspConfig(yaw_samples=6, rim_pinch=("cup",)))
    top = fr.approach_kind == "top"
    rim = fr.finger_drop > 0      # with rim_pinch=("cup",): rim pinches and grasps across the rim
    assert rim.sum() == 6 * 2 and (top & ~rim).sum() == 6 * 2 and (~top).sum() == 6 * 2 * 2
    assert np.all(top[rim])
    np.testing.assert_allclose(np.linalg.norm(fr.axis, axis=1), 1.0)
    np.testing.assert_allclose((fr.axis * fr.approach).sum(1), 0.0, atol=1e-12)
    assert np.allclose(fr.approach[~top, 2], 0.0) and np.allclose(fr.axis[:, 2], 0.0)
    # cup walls: the half width at the contact height follows the linear taper (radius 3 cm at the bottom)
    across = top & ~rim
    z_local = fr.centre[across][0, 2] - 0.04
    r_ref = 0.03 + 0.01 * (z_local + 0.04) / 0.08
    np.testing.assert_allclose(fr.half_t[across], r_ref, rtol=1e-9)
    # the rim pinch's thumb presses on the hollow wall's inside: centre mid-wall, 12 mm under the rim
    z_t = 0.04 - 0.012
    r_out = 0.03 + 0.01 * (z_t + 0.04) / 0.08
    np.testing.assert_allclose(np.linalg.norm(fr.centre[rim, :2], axis=1), r_out - objects.VESSEL_WALL / 2)
    np.testing.assert_allclose(fr.half_t[rim], objects.VESSEL_WALL / 2)
    no_rim = grasp.grasp_frames(spec, (0.0, 0.0, 0.04), config=grasp.GraspConfig(yaw_samples=6))   # the default
    assert no_rim.centre.shape[0] == fr.centre.shape[0] - 12 and not (no_rim.finger_drop > 0).any()
    with pytest.raises(ValueError, match="rim_pinch"):
        grasp.GraspConfig(rim_pinch=("bottle",))
    with pytest.raises(ValueError, match="preshapes"):
        grasp.GraspConfig(preshapes=("fist",))
    with pytest.raises(ValueError, match="pos"):
        grasp.grasp_frames(spec, (0.0, np.nan, 0.0))
    p = _cube_plan()[3]
    sub = p.select(p.feasible)
    assert sub.candidates.batch_size == int(p.feasible.sum())
    q = grasp.rotation_quat(np.eye(3))
    np.testing.assert_allclose(q, [1, 0, 0, 0])
    assert isinstance(dataclasses.asdict(grasp.default_config()), dict)


def test_bottle_side_grasp_holds_in_mujoco_c():
    """Side grasps across the bottle's body (below the shoulder) are planned IK-feasible and hold the bottle
    through the lift and the six-direction disturbance on MuJoCo C: at least 6 of the 8 planned side pinches
    (6 hold; the two that fail end at 2.0 and 2.1 cm against the 2 cm bound) and of the 8 side power grasps (all 8
    hold). Until session 13 the power grasps' outer fingers (index, little) were aimed at a horizontal chord of
    the body 27 mm off its axis, 15 mm inside the surface, though in a side grasp they sit 27 mm above and
    below the thumb on the widest chord; then none of the 8 held."""
    hand = H.paper_hand()
    spec = objects.ObjectSpec("bottle", (0.032, 0.2, 0.014, 0.04, 0.04), mass=0.4, friction=(0.7, 0.01, 1e-4))
    pos = np.array([0.0, 0.0, objects.object_rest_z(spec)])
    # 4 directions: 24 candidates like the cube's plan (same IK compile)
    plan = grasp.plan_grasps(hand, spec, pos, config=grasp.GraspConfig(yaw_samples=4))
    side = (plan.approach_kind == "side") & plan.feasible
    assert side.any()
    # the side contacts lie on the body: below the shoulder, on the body radius
    tips = plan.fingertip_targets[side][:, 0]                      # thumbs
    z_shoulder = pos[2] + 0.1 - 0.04 - 0.04
    assert (tips[:, 2] < z_shoulder).all()
    np.testing.assert_allclose(np.linalg.norm(tips[:, :2] - pos[:2], axis=1),
                               0.032 - grasp.default_config().bottle_squeeze, atol=1e-6)
    sub = plan.select(side)
    res = sim.GraspValidator(hand, spec, object_pos=pos).validate_c(sub.candidates, nthread=2).numpy()
    pinch = sub.preshape == "pinch"
    assert pinch.sum() == 8 and (~pinch).sum() == 8, sub.preshape
    assert res["success"][pinch].sum() >= 6, res
    assert res["success"][~pinch].sum() >= 6, res
    assert not res["unstable"].any()


@pytest.mark.parametrize("kind", ["bowl", "cup"])
def test_half_width_matches_the_collision_hull(kind):
    """The planner's wall distance (the bowl's rounded profile, the cup's taper) against the convex hull of
    the collision mesh's vertices as MuJoCo compiled them, along +x (a hull face normal)."""
    spec = objects.sample_object(kind, np.random.default_rng(3))
    from scipy.spatial import ConvexHull

    m = objects.object_spec(spec, pos=(0, 0, 0), floor=False).compile()
    vs = []
    # every collision part (the bowl's wall is tiled by many); the outer surface is their union's hull
    for g in range(m.ngeom):
        if not m.geom(g).name.startswith("object_col"):
            continue
        mid = m.geom_dataid[g]
        v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]].astype(np.float64)
        # mesh vertices are stored in the mesh frame; the geom's pose maps them to the body
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, m.geom_quat[g])
        vs.append(v @ R.reshape(3, 3).T + m.geom_pos[g])
    eq = ConvexHull(np.concatenate(vs)).equations           # n . x + b <= 0 inside
    hh = objects.object_half_height(spec)
    for z in np.linspace(-0.8 * hh, 0.8 * hh, 5):
        # the hull's extent along +x at height z: the largest t with n0 t + n2 z + b <= 0 for every face
        n0, n2, bb = eq[:, 0], eq[:, 2], eq[:, 3]
        pos_ = n0 > 1e-12
        r_ref = np.min((-bb[pos_] - n2[pos_] * z) / n0[pos_])
        np.testing.assert_allclose(grasp._half_width(spec, z, 0.0), r_ref, atol=2e-4)


def test_bowl_rim_pinch_geometry_and_hold():
    """A bowl's top grasps are rim pinches: the thumb's closing target lies inside the hollow wall's inner
    surface (it presses outward), the fingers' outside its outer surface and lower (they press inward
    under the rim); the MuJoCo C validation of the plan holds the bowl with some candidate."""
    hand = H.paper_hand()
    spec = objects.ObjectSpec("bowl", (0.032, 0.068, 0.06), mass=0.3)
    pos = np.array([0.03, 0.0, objects.object_rest_z(spec)])
    # 12 azimuths x 2 pre-shapes: 24 candidates, the cube plan's IK compile is reused
    cfg = grasp.GraspConfig(yaw_samples=12, side=False)
    plan = grasp.plan_grasps(hand, spec, pos, config=cfg)
    assert plan.feasible.shape == (24,) and np.all(plan.approach_kind == "top")
    prof = objects.bowl_collision_profile(spec.params)
    # the closing targets: squeeze beyond the contact surface (thumb outward, fingers inward)
    tips = plan.fingertip_targets
    r = np.linalg.norm(tips[..., :2] - pos[:2], axis=-1)
    z = tips[..., 2] - pos[2]
    r_out = np.interp(z, prof[:, 1], prof[:, 0])
    wall = objects.VESSEL_WALL
    np.testing.assert_allclose(r[:, 0], r_out[:, 0] - wall + cfg.squeeze, atol=1e-6)
    fingers = np.isfinite(r[:, 1:])
    lat = np.broadcast_to(np.array([grasp._LATERAL[p] for p in plan.preshape]), fingers.shape)
    # finger targets: (outer radius along the axis at the lateral offset) - squeeze, measured in the plane
    ax = np.sqrt(np.maximum(r[:, 1:] ** 2 - lat ** 2, 0))
    ref = np.sqrt(r_out[:, 1:] ** 2 - lat ** 2) - cfg.squeeze
    np.testing.assert_allclose(ax[fingers], ref[fingers], atol=1e-6)
    assert np.all(z[:, 1:][fingers] < z[:, :1].repeat(4, 1)[fingers] - 0.01)     # fingers lower than the thumb
    res = sim.GraspValidator(hand, spec, object_pos=pos).validate_c(plan.candidates[::3], nthread=2).numpy()
    assert res["success"].any() and not res["unstable"].any(), res


@pytest.mark.parametrize("kind", ["bowl", "cup"])
def test_vessel_collision_model_is_hollow(kind):
    """A bowl's and a cup's collision parts leave the cavity free (a fingertip fits inside the rim) and carry
    the mass of a uniform-density shell (their volumes: the convex hulls of their vertices)."""
    from scipy.spatial import ConvexHull

    if kind == "bowl":
        spec = objects.ObjectSpec("bowl", (0.03, 0.07, 0.06), mass=0.25)
        probe = np.array([[0.0, 0.0, 0.0], [0.045, 0.0, 0.02], [0.0, -0.05, 0.025]])   # inside the cavity
    else:
        spec = objects.ObjectSpec("cup", (0.03, 0.04, 0.08), mass=0.25)
        probe = np.array([[0.0, 0.0, -0.03], [0.028, 0.0, 0.03], [0.0, -0.024, -0.02]])
    mj = objects.object_spec(spec, pos=(0, 0, 0), floor=False)
    m = mj.compile()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cols = [g for g in range(m.ngeom) if m.geom(g).name.startswith("object_col")]
    assert len(cols) == 1 + objects.N_SIDES * (objects.BOWL_BANDS if kind == "bowl" else 1)
    vols = []
    for g in cols:
        mid = m.geom_dataid[g]
        v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]].astype(np.float64)
        v = v @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
        hull = ConvexHull(v)
        vols.append(hull.volume)
        inside = np.all(probe @ hull.equations[:, :3].T + hull.equations[:, 3] <= 1e-9, axis=1)
        assert not inside.any(), m.geom(g).name
    masses = np.array([g.mass for g in mj.geoms if g.name.startswith("object_col")])
    assert masses.shape == (len(cols),)
    np.testing.assert_allclose(m.body_mass[m.body("object").id], spec.mass, rtol=1e-5)
    np.testing.assert_allclose(masses / masses.sum(), np.array(vols) / np.sum(vols), rtol=1e-4)


def test_wide_objects_get_a_narrower_preshape():
    """A wide cup across its rim (9 cm) leaves no room for the widest pre-shape opening within the hand's
    span: the planner falls back to a narrower one (still outside the surface), a cube keeps the widest."""
    hand, _, _, plan = _cube_plan()
    cfg = grasp.default_config()
    assert cfg.open_offsets[0] == cfg.open_offset and cfg.open_offsets[-1] == cfg.open_min
    top = plan.approach_kind == "top"
    assert np.all(plan.open_offset[top & plan.feasible] == cfg.open_offset)
    spec = objects.ObjectSpec("cup", (0.036, 0.045, 0.1), mass=0.2)
    pos = np.array([0.0, 0.0, objects.object_rest_z(spec)])
    bp = grasp.plan_grasps(hand, spec, pos, config=grasp.GraspConfig(yaw_samples=12, side=False))
    assert bp.open_offset.shape == (24,) and np.all(bp.open_offset < cfg.open_offset)
    assert np.all(np.isin(bp.open_offset, cfg.open_offsets))
    with pytest.raises(ValueError, match="open_min"):
        grasp.GraspConfig(open_min=0.05)


def test_bottle_power_grasps_wrap_the_body():
    """A bottle's side power grasps wrap: MuJoCo's kinematics of the mounted hand put every closing fingertip of
    the IK-feasible ones inside the body (pressing), ``wrap_angle`` past the widest chord (on the far side of
    the axis from the palm), and every pre-shape fingertip outside it; ``wrap_angle=0`` gives the plain power
    grasps (contacts on the widest chord). Side pinches and top grasps never wrap."""
    hand = H.paper_hand()
    spec = objects.ObjectSpec("bottle", (0.032, 0.2, 0.014, 0.04, 0.04), mass=0.4, friction=(0.7, 0.01, 1e-4))
    pos = np.array([0.0, 0.0, objects.object_rest_z(spec)])
    cfg = grasp.GraspConfig(yaw_samples=4)
    plan = grasp.plan_grasps(hand, spec, pos, config=cfg)
    wrap = (plan.approach_kind == "side") & (plan.preshape == "power")
    np.testing.assert_array_equal(plan.wrap, np.where(wrap, cfg.wrap_angle, 0.0))
    sel = wrap & plan.feasible
    assert sel.sum() >= 4, plan.ik_error[wrap]
    sub = plan.select(sel)
    tips = _mounted_tips(hand, sub.candidates)
    a = np.asarray(sub.candidates.approach, np.float64)                # [n, 3] toward the axis, horizontal
    r = 0.032
    sq = cfg.bottle_squeeze
    for name in ("q_close", "q_pre"):
        rel = tips[name][..., :2] - pos[:2]                            # [n, 5, 2] from the axis
        rad = np.linalg.norm(rel, axis=-1)
        if name == "q_close":
            assert (rad <= r - cfg.min_squeeze + 1e-4).all(), rad        # pressing into the body
            # the planned contacts (r - squeeze from the axis) lie wrap_angle past the chord through the axis
            t = sub.fingertip_targets[..., :2] - pos[:2]
            np.testing.assert_allclose(np.linalg.norm(t, axis=-1), r - sq, atol=1e-6)
            np.testing.assert_allclose(np.einsum("nfi,ni->nf", t, a[:, :2]), (r - sq) * np.sin(cfg.wrap_angle),
                                       atol=1e-6)
            # MuJoCo's tips: on the far side of the axis, and off their contact (tangentially, vertically)
            # by at most the IK tolerance
            assert (np.einsum("nfi,ni->nf", rel, a[:, :2]) > 0).all()
            d = tips[name] - sub.fingertip_targets
            radial = np.concatenate([t / np.linalg.norm(t, axis=-1, keepdims=True), np.zeros(t.shape[:-1] + (1,))],
                                    -1)
            along = np.einsum("nfi,nfi->nf", d, radial)
            perp = np.linalg.norm(d - along[..., None] * radial, axis=-1)
            assert (perp <= cfg.max_ik_error + 1e-4).all(), perp
        else:
            assert (rad > r).all(), rad                                 # the opened hand clears the body
    plain = grasp.plan_grasps(hand, spec, pos, config=dataclasses.replace(cfg, wrap_angle=0.0))
    assert not plain.wrap.any()
    t0 = plain.fingertip_targets[wrap][..., :2] - pos[:2]
    np.testing.assert_allclose(np.einsum("nfi,ni->nf", t0, np.asarray(plain.candidates.approach)[wrap][:, :2]),
                               0.0, atol=1e-6)
    with pytest.raises(ValueError, match="wrap_angle"):
        grasp.GraspConfig(wrap_angle=2.0)
    with pytest.raises(ValueError, match="wrap_standoff_grid"):
        grasp.GraspConfig(wrap_standoff_grid=(0.0,))
