"""jaxhand.world.objects: sampled sizes, MJCF that MuJoCo compiles and MJX accepts, masses, extents, resting height."""
import mujoco
import numpy as np
import pytest

from jaxhand.world import objects
from jaxhand.world.objects import CLASSES, ObjectSpec, add_object, add_object_body, sample_object

_ALLOWED_COLLISION = {int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_SPHERE),
                      int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_MESH)}


def _model(specs, names, poses, mj=None) -> mujoco.MjSpec:
    """An MjSpec (``mj`` or a new one) holding the objects ``specs`` named ``names`` at ``poses``."""
    mj = mujoco.MjSpec() if mj is None else mj
    for s, n, p in zip(specs, names, poses):
        add_object(mj, s, n, p)
    return mj


def _specs(seed=0, per_kind=3):
    rng = np.random.default_rng(seed)
    return [sample_object(k, rng) for k in CLASSES for _ in range(per_kind)]


def _geom_world_points(m, d, g):
    """Surface sample points of geom g in the world (float64): mesh vertices or primitive extremes."""
    t = m.geom_type[g]
    R = d.geom_xmat[g].reshape(3, 3)
    x = d.geom_xpos[g]
    if t == mujoco.mjtGeom.mjGEOM_MESH:
        mid = m.geom_dataid[g]
        v = m.mesh_vert[m.mesh_vertadr[mid]: m.mesh_vertadr[mid] + m.mesh_vertnum[mid]].astype(np.float64)
        return x + v @ R.T
    s = m.geom_size[g]
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        c = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * s
        return x + c @ R.T
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return x + np.concatenate([np.eye(3), -np.eye(3)]) * s[0]
    if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        ends = np.array([[0, 0, s[1]], [0, 0, -s[1]]])
        return np.concatenate([x + e @ R.T + np.concatenate([np.eye(3), -np.eye(3)]) * s[0] for e in ends])
    if t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        ang = np.linspace(0, 2 * np.pi, 65)
        ring = np.stack([np.cos(ang) * s[0], np.sin(ang) * s[0], np.zeros_like(ang)], 1)
        return np.concatenate([x + (ring + [0, 0, z]) @ R.T for z in (s[1], -s[1])])
    raise AssertionError(f"unexpected geom type {t}")


def test_sample_ranges_and_determinism():
    rng = np.random.default_rng(123)
    for _ in range(40):
        for k in CLASSES:
            s = sample_object(k, rng)
            p = s.params
            assert s.kind == k and 0 < s.mass < 1.0
            assert 0.5 <= s.friction[0] <= 1.2
            if k == "cube":
                assert 0.04 <= p["edge"] <= 0.07
            elif k == "cup":
                assert 0.07 <= p["height"] <= 0.10 and p["radius_bottom"] < p["radius_top"] <= 0.045
            elif k == "bowl":
                assert 0.12 <= 2 * p["radius_top"] <= 0.15 and 0.05 <= p["height"] <= 0.07
            elif k == "bottle":
                assert 0.06 <= 2 * p["radius"] <= 0.07 and 0.18 <= p["height"] <= 0.22
                assert p["neck_radius"] < p["radius"]
            # Every object fits a ~19 cm hand's grasp: its narrowest horizontal extent is under 15 cm.
            assert 2 * objects.object_half_extents(s)[:2].min() < 0.15
    a = [sample_object(k, np.random.default_rng(7)) for k in CLASSES]
    b = [sample_object(k, np.random.default_rng(7)) for k in CLASSES]
    assert a == b


def test_mjcf_compiles_masses_geoms_and_extents():
    specs = _specs()
    names = [f"obj{i}" for i in range(len(specs))]
    # Space them out on a grid so nothing touches.
    poses = [(0.3 * (i % 6), 0.3 * (i // 6), objects.object_rest_z(s)) for i, s in enumerate(specs)]
    m = _model(specs, names, poses).compile()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    for s, n, p in zip(specs, names, poses):
        b = m.body(n).id
        assert m.body_mass[b] == pytest.approx(s.mass, rel=1e-5)
        assert m.jnt_type[m.joint(f"{n}_free").id] == mujoco.mjtJoint.mjJNT_FREE
        gids = np.nonzero(m.geom_bodyid == b)[0]
        col = [g for g in gids if m.geom_contype[g] or m.geom_conaffinity[g]]
        vis = [g for g in gids if not (m.geom_contype[g] or m.geom_conaffinity[g])]
        assert col and vis
        for g in col:
            assert int(m.geom_type[g]) in _ALLOWED_COLLISION
            assert m.geom_margin[g] == 0 and m.geom_group[g] == 3
            assert np.allclose(m.geom_friction[g], s.friction)
        for g in vis:
            assert m.geom_group[g] == 2
        # Collision points span exactly the documented half extents around the body origin.
        pts = np.concatenate([_geom_world_points(m, d, g) for g in col]) - np.asarray(p)
        ext = objects.object_half_extents(s)
        np.testing.assert_allclose(pts.max(0), ext, atol=2e-4)
        np.testing.assert_allclose(pts.min(0), -ext, atol=2e-4)
        assert objects.object_bottom_z(s) == pytest.approx(-ext[2])
        # Visual geometry stays within the visual extents (and close to the collision shape).
        vpts = np.concatenate([_geom_world_points(m, d, g) for g in vis]) - np.asarray(p)
        vext = objects.object_half_extents(s, visual=True)
        assert np.all(np.abs(vpts) <= vext + 2e-3)
        assert np.all(vpts.max(0) >= vext - 0.01)


def test_bottle_body_hull_is_a_finer_polygon():
    """A bottle's body collides as a BOTTLE_SIDES-gon circumscribing its circle (its yaw is unseen, so the
    polygon should matter little): MuJoCo's compiled hull keeps the body's vertex rings, each of n points at
    r / cos(pi / n) from the axis at n distinct angles."""
    s = sample_object("bottle", np.random.default_rng(5))
    m = _model([s], ["b"], [(0.0, 0.0, objects.object_rest_z(s))]).compile()
    mid = m.mesh("b_hull").id
    v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
    r, n = s.params["radius"], objects.BOTTLE_SIDES
    assert objects.hull_sides("bottle") == n == 20 and objects.hull_sides("can") == objects.N_SIDES
    rad = np.linalg.norm(v[:, :2], axis=1)
    bottom = np.isclose(rad, r / np.cos(np.pi / n), atol=1e-6)
    assert bottom.sum() >= 2 * n                 # the body's base and shoulder-start rings
    ang = np.sort(np.arctan2(v[bottom, 1], v[bottom, 0]))
    assert len(np.unique(np.round(ang, 6))) == n


def test_mjx_accepts_objects_against_hand_primitives():
    from mujoco import mjx

    specs = [sample_object(k, np.random.default_rng(3)) for k in CLASSES]
    names = [f"o{i}" for i in range(len(specs))]
    poses = [(0.0, 0.0, objects.object_rest_z(s)) for s in specs]
    # Hand-like primitives that collide with everything (MJX raises NotImplementedError for missing pairs).
    mj = mujoco.MjSpec()
    G = mujoco.mjtGeom
    mj.worldbody.add_geom(name="floor", type=G.mjGEOM_PLANE, size=[1, 1, 0.1])
    finger = mj.worldbody.add_body(name="finger", pos=[0, 0, 0.3])
    finger.add_freejoint()
    finger.add_geom(type=G.mjGEOM_CAPSULE, size=[0.01, 0.02, 0])
    finger.add_geom(type=G.mjGEOM_BOX, size=[0.02, 0.02, 0.01], pos=[0, 0, 0.05])
    finger.add_geom(type=G.mjGEOM_SPHERE, size=[0.01, 0, 0], pos=[0, 0, 0.1])
    m = _model(specs, names, poses, mj).compile()
    mjx.put_model(m)  # raises on any unsupported collision pair or mesh margin


@pytest.mark.parametrize("kind", CLASSES)
def test_rests_at_documented_height(kind):
    s = sample_object(kind, np.random.default_rng(11))
    m = objects.object_spec(s, pos=(0.0, 0.0, objects.object_rest_z(s) + 0.01)).compile()
    d = mujoco.MjData(m)
    for _ in range(600):
        mujoco.mj_step(m, d)
    assert d.qpos[2] == pytest.approx(objects.object_rest_z(s), abs=1e-3)
    # Upright: body z axis still vertical.
    R = d.xmat[m.body("object").id].reshape(3, 3)
    assert R[2, 2] > 0.999


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="kind"):
        ObjectSpec("chair", (0.1,))
    with pytest.raises(ValueError, match="size"):
        ObjectSpec("cube", (0.1, 0.2))
    with pytest.raises(ValueError, match="> 0"):
        ObjectSpec("ball", (-0.01,))
    with pytest.raises(ValueError, match="finite"):
        ObjectSpec("ball", (float("nan"),))
    with pytest.raises(ValueError, match="neck_radius"):
        ObjectSpec("bottle", (0.03, 0.2, 0.04, 0.03, 0.03))
    with pytest.raises(ValueError, match="mass"):
        ObjectSpec("cube", (0.05,), mass=0.0)
    with pytest.raises(ValueError, match="rgba"):
        ObjectSpec("cube", (0.05,), rgba=(1, 2, 0, 1))
    with pytest.raises(ValueError, match="friction"):
        ObjectSpec("cube", (0.05,), friction=(-1, 0, 0))
    with pytest.raises(ValueError, match="kind"):
        sample_object("chair", np.random.default_rng(0))
    with pytest.raises(TypeError, match="Generator"):
        sample_object("cube", 0)
    s = sample_object("cube", np.random.default_rng(0))
    wb = mujoco.MjSpec().worldbody
    with pytest.raises(ValueError, match="pos"):
        add_object_body(wb, s, "a", (0, 0))
    with pytest.raises(ValueError, match="quat"):
        add_object_body(wb, s, "a", (0, 0, 0), quat=(0, 0, 0, 0))
    with pytest.raises(ValueError, match="name"):
        add_object_body(wb, s, 'a"b', (0, 0, 0))
    with pytest.raises(ValueError, match="condim"):
        add_object_body(wb, s, "a", (0, 0, 0), condim=2)


def test_class_distribution_bounds_the_sampler():
    """class_distribution gives the ranges sample_object draws from (what robust validation may assume)."""
    rng = np.random.default_rng(5)
    for k in CLASSES:
        dist = objects.class_distribution(k)
        for _ in range(30):
            s = sample_object(k, rng)
            assert dist["mass"][0] <= s.mass <= dist["mass"][1]
            lo, hi = dist["friction"]["sliding"]
            assert lo <= s.friction[0] <= hi
            p = s.params
            for name, (a, b) in dist["size"].items():
                v = p["radius_bottom"] / p["radius_top"] if name == "bottom_ratio" else p[name]
                assert a - 1e-12 <= v <= b + 1e-12, (k, name, v)
    with pytest.raises(ValueError, match="unknown object kind"):
        objects.class_distribution("plate")


@pytest.mark.parametrize("kind", CLASSES)
def test_inflated_grows_every_side_by_the_margin_and_stands_on_the_same_surface(kind):
    s = sample_object(kind, np.random.default_rng(5))
    m_ = 0.004
    big = objects.inflated(s, m_)
    pos = (0.0, 0.0, objects.object_rest_z(big))
    assert big.kind == s.kind and big.mass == s.mass and big.friction == s.friction
    pts = {}
    for name, spec, p in (("small", s, (0.0, 0.0, objects.object_rest_z(s))), ("big", big, tuple(pos))):
        m = objects.object_spec(spec, pos=p, floor=False).compile()
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        b = m.body("object").id
        col = [g for g in np.nonzero(m.geom_bodyid == b)[0] if m.geom_contype[g] or m.geom_conaffinity[g]]
        pts[name] = np.concatenate([_geom_world_points(m, d, g) for g in col])
    lo_s, hi_s = pts["small"].min(0), pts["small"].max(0)
    lo_b, hi_b = pts["big"].min(0), pts["big"].max(0)
    # MuJoCo's compiled collision geometry: every horizontal side out by the margin, the bottom on the surface
    np.testing.assert_allclose(hi_b[:2] - hi_s[:2], m_, atol=2e-5)
    np.testing.assert_allclose(lo_s[:2] - lo_b[:2], m_, atol=2e-5)
    assert lo_b[2] == pytest.approx(0.0, abs=1e-6) and lo_s[2] == pytest.approx(0.0, abs=1e-6)
    grow_up = 2 * m_ if kind in ("cube", "ball") else 0.0
    assert hi_b[2] - hi_s[2] == pytest.approx(grow_up, abs=2e-5)
    assert objects.inflated(s, 0.0) == s
    with pytest.raises(ValueError, match="margin"):
        objects.inflated(s, -0.001)
    with pytest.raises(ValueError, match="margin"):
        objects.inflated(s, float("nan"))
