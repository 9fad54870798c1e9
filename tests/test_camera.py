"""jaxhand.world.camera: intrinsics, projection, MuJoCo pose conversion, rendered depth to world points, and the
object position from a box. References: float64 NumPy pinhole maths written here and MuJoCo's renderer."""
import math

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxhand.perception import depth as D
from jaxhand.world import camera as C
from jaxhand.world import scene as S
from jaxhand.world.objects import ObjectSpec, object_half_extents, object_rest_z, sample_object


def _render_model(xml, height, width, cam="c"):
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    with mujoco.Renderer(m, height, width) as r:
        r.update_scene(d, cam)
        r.enable_depth_rendering()
        depth = r.render().copy()
        r.enable_segmentation_rendering()
        r.update_scene(d, cam)
        seg = r.render().copy()
    return m, d, depth, seg


def test_kinect_intrinsics_against_pinhole_reference():
    k = C.kinect_v2_intrinsics()
    f_ref = 212.0 / math.tan(math.radians(30.0))
    assert (k.height, k.width) == (424, 512)
    assert k.fx == pytest.approx(f_ref) and k.fy == pytest.approx(f_ref)
    assert (k.cx, k.cy) == (256.0, 212.0)
    assert math.degrees(k.fovy) == pytest.approx(60.0)
    assert math.degrees(k.fovx) == pytest.approx(math.degrees(2 * math.atan(256 / f_ref)))
    assert abs(math.degrees(k.fovx) - 70.6) < 1.0  # the datasheet's horizontal FOV, within a degree
    np.testing.assert_allclose(k.K, [[f_ref, 0, 256], [0, f_ref, 212], [0, 0, 1]])
    small = C.kinect_v2_intrinsics(96, 128)
    assert math.degrees(small.fovy) == pytest.approx(60.0)
    assert C.Intrinsics.from_dict(k.to_dict()) == k


@settings(max_examples=25, deadline=None)
@given(st.floats(0.5, 4.0), st.floats(-200, 700), st.floats(-100, 500))
def test_unproject_project_roundtrip(z, u, v):
    k = C.kinect_v2_intrinsics()
    p = C.unproject(np.array([u, v]), np.float64(z), k)
    # Reference: x = (u - cx) z / fx, y = (v - cy) z / fy.
    np.testing.assert_allclose(p, [(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], rtol=1e-12, atol=1e-12)
    uv, zz = C.project(p, k)
    np.testing.assert_allclose(uv, [u, v], atol=1e-9)
    assert zz == pytest.approx(z)


def test_projection_works_under_jax_jit():
    import jax
    import jax.numpy as jnp

    k = C.kinect_v2_intrinsics(96, 128)
    rng = np.random.default_rng(0)
    uv = rng.uniform(0, 128, (7, 2))
    z = rng.uniform(0.5, 2.0, 7)
    f = jax.jit(lambda a, b: C.project(C.unproject(a, b, k), k))
    uv2, z2 = f(jnp.asarray(uv, jnp.float32), jnp.asarray(z, jnp.float32))
    assert isinstance(uv2, jax.Array)
    np.testing.assert_allclose(np.asarray(uv2), uv, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(np.asarray(z2), z, rtol=1e-6)


def test_pose_conversion_against_mujoco_render():
    """A small sphere at a known world point renders where the pinhole model + pose_from_mujoco put it."""
    H, W = 240, 320
    eye, target = np.array([0.4, -0.7, 1.3]), np.array([0.05, 0.02, 0.75])
    T = C.look_at(eye, target)
    ball = np.array([0.12, 0.08, 0.8])
    xml = f"""<mujoco><visual><global offwidth="{W}" offheight="{H}"/></visual><worldbody>
      <light pos="0 0 3"/>
      <camera name="c" pos="{' '.join(map(str, eye))}" xyaxes="{' '.join(map(str, C.mujoco_xyaxes(T)))}" fovy="60"/>
      <geom name="ball" type="sphere" size="0.02" pos="{' '.join(map(str, ball))}"/>
    </worldbody></mujoco>"""
    m, d, depth, seg = _render_model(xml, H, W)
    T_mj = C.pose_from_mujoco(d.cam_xpos[0], d.cam_xmat[0])
    np.testing.assert_allclose(T_mj, T, atol=1e-6)
    # OpenCV axes: z looks at the target, y points down in the world.
    assert np.dot(T_mj[:3, 2], (target - eye) / np.linalg.norm(target - eye)) == pytest.approx(1.0)
    assert T_mj[2, 1] < 0
    k = C.Intrinsics.from_fovy(math.radians(60), H, W)
    uv, z = C.project(C.transform_points(C.invert_pose(T_mj), ball), k)
    rows, cols = np.nonzero(seg[..., 0] == m.geom("ball").id)
    assert len(rows) > 30
    centroid = np.array([cols.mean() + 0.5, rows.mean() + 0.5])
    np.testing.assert_allclose(centroid, uv, atol=0.5)


def test_rendered_depth_is_z_depth():
    """Looking straight down at the floor from 1 m: every pixel reads 1 m (the ray length would reach
    1/cos of the corner angle, 1.28 m)."""
    H, W = 60, 80
    xml = f"""<mujoco><visual><global offwidth="{W}" offheight="{H}"/><map znear="0.01" zfar="20"/></visual>
      <statistic extent="1"/><worldbody><light pos="0 0 3"/>
      <geom type="plane" size="5 5 0.1"/><camera name="c" pos="0 0 1" xyaxes="1 0 0 0 1 0" fovy="60"/>
    </worldbody></mujoco>"""
    _, _, depth, _ = _render_model(xml, H, W)
    np.testing.assert_allclose(depth, 1.0, atol=1e-3)
    k = C.Intrinsics.from_fovy(math.radians(60), H, W)
    corner_ray = np.linalg.norm(C.unproject(np.array([0.5, 0.5]), 1.0, k))
    assert corner_ray > 1.2


@pytest.fixture(scope="module")
def kinect_scene():
    """Objects apart from one another on a table, one Kinect-resolution frame."""
    rng = np.random.default_rng(5)
    cfg = S.default_config()
    tz = cfg.table_height
    kinds_xy = [("cube", (-0.16, 0.06)), ("cup", (0.0, 0.10)), ("bottle", (0.17, 0.12)), ("ball", (-0.12, -0.10)),
                ("bowl", (0.05, -0.08)), ("can", (0.2, -0.06))]
    objs = []
    for i, (k, (x, y)) in enumerate(kinds_xy):
        spec = sample_object(k, rng)
        objs.append(S.PlacedObject(f"obj{i}", spec, (x, y, object_rest_z(spec, tz)), float(rng.uniform(-np.pi, np.pi))))
    T = C.look_at((0.05, -0.55, tz + 0.55), (0.02, 0.02, tz))
    scene = S.make_scene(objs, T, cfg)
    return scene, S.render(scene)


def test_unprojected_cube_pixels_lie_on_its_surface(kinect_scene):
    scene, out = kinect_scene
    cube = scene.objects[0]
    e = object_half_extents(cube.spec)[0]
    pts, valid = C.depth_to_points(out.depth, out.intrinsics, out.T_world_cam)
    mask = (out.segmentation == 0) & valid
    assert mask.sum() > 500
    # Cube frame (float64 reference): translate, then undo the yaw.
    c, s = math.cos(cube.yaw), math.sin(cube.yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    local = (pts[mask] - np.asarray(cube.pos)) @ R
    # Every point is on the surface: its largest coordinate magnitude is the half edge.
    np.testing.assert_allclose(np.abs(local).max(axis=1), e, atol=2e-3)
    top = local[local[:, 2] > e - 1e-3]
    assert len(top) > 100
    np.testing.assert_allclose(top[:, 2], e, atol=1.5e-3)
    # The whole top face is seen: its points span the square to within a few millimetres.
    np.testing.assert_allclose(top[:, :2].max(axis=0), [e, e], atol=4e-3)
    np.testing.assert_allclose(top[:, :2].min(axis=0), [-e, -e], atol=4e-3)
    # Hence the cube's centre from its top face's points to within millimetres.
    centre = np.r_[0.5 * (top[:, :2].max(0) + top[:, :2].min(0)), top[:, 2].mean() - e]
    assert np.linalg.norm(centre) < 3e-3


def test_object_position_from_box_all_kinds(kinect_scene):
    scene, out = kinect_scene
    boxes, areas = S.visible_boxes(out.segmentation, len(scene.objects), 50)
    assert (areas > 0).all()
    for i, o in enumerate(scene.objects):
        b = boxes[i]
        w, h = b[2] - b[0], b[3] - b[1]
        # A loose box: background table, floor and other objects leak in.
        loose = b + np.array([-0.1 * w, -0.1 * h, 0.1 * w, 0.1 * h])
        p = D.object_position_from_box(loose, out.depth, out.intrinsics, out.T_world_cam, table_z=scene.table_z)
        assert np.linalg.norm(p - np.asarray(o.pos)) < 5e-3, (o.spec.kind, p, o.pos)

def test_support_plane_from_depth(kinect_scene):
    scene, out = kinect_scene
    z = D.estimate_support_z(out.depth, out.intrinsics, out.T_world_cam)
    assert abs(z - scene.table_z) < 2e-3
    # With the floor filling most of the view it is still the table that is found (the highest plane).
    floor_heavy = S.render(S.make_scene(scene.objects[:1], C.look_at((0.0, -1.0, 1.5), (0.0, -0.3, 0.45)), scene.config))
    pts, valid = C.depth_to_points(floor_heavy.depth, floor_heavy.intrinsics, floor_heavy.T_world_cam)
    zs = pts[..., 2][valid]
    assert (np.abs(zs) < 5e-3).mean() > 2 * (np.abs(zs - scene.table_z) < 5e-3).mean()
    assert abs(D.estimate_support_z(floor_heavy.depth, floor_heavy.intrinsics, floor_heavy.T_world_cam)
               - scene.table_z) < 2e-3


def test_object_position_with_touching_and_occluding_neighbours():
    """A short cube touching a taller bottle, and a can partly hidden behind a ball."""
    cfg = S.default_config()
    tz = cfg.table_height
    cube = ObjectSpec("cube", (0.05,))
    bottle = ObjectSpec("bottle", (0.032, 0.2, 0.014, 0.04, 0.04))
    can = ObjectSpec("can", (0.03, 0.11))
    ball = ObjectSpec("ball", (0.035,))
    objs = [S.PlacedObject("cube", cube, (-0.1, 0.0, object_rest_z(cube, tz)), 0.0),
            S.PlacedObject("bottle", bottle, (-0.1 + 0.025 + 0.032 + 0.001, 0.0, object_rest_z(bottle, tz)), 0.0),
            S.PlacedObject("can", can, (0.12, 0.12, object_rest_z(can, tz)), 0.0),
            S.PlacedObject("ball", ball, (0.10, 0.02, object_rest_z(ball, tz)), 0.0)]
    T = C.look_at((0.0, -0.6, tz + 0.5), (0.0, 0.03, tz))
    scene = S.make_scene(objs, T, cfg)
    out = S.render(scene)
    boxes, areas = S.visible_boxes(out.segmentation, len(objs), 50)
    # The ball hides part of the can.
    full_can = S.render(S.make_scene([objs[2]], T, cfg))
    assert areas[2] < 0.9 * (full_can.segmentation == 0).sum()
    for i, o in enumerate(objs):
        p = D.object_position_from_box(boxes[i], out.depth, out.intrinsics, out.T_world_cam, table_z=tz)
        assert np.linalg.norm(p - np.asarray(o.pos)) < 6e-3, (o.name, p, o.pos)


def test_tall_object_near_the_image_edge_keeps_its_top():
    """Perspective shifts a bottle's cap sideways near the image's edge (a third of its box width off the box
    centre): the band-column test takes the cap for a taller neighbour and measures a lower top; the foot test
    (the cap's axis where it meets the table) keeps it, and localize uses it for bottles."""
    from jaxhand.perception import localize as L

    cfg = S.SceneConfig(camera=S.CameraConfig(height=212, width=256))
    tz = cfg.table_height
    bottle = ObjectSpec("bottle", (0.032, 0.21, 0.015, 0.045, 0.035))
    T = C.look_at((0.0, -0.55, tz + 0.5), (0.0, 0.0, tz))
    for xy in [(0.3, 0.15), (-0.25, 0.12)]:
        o = S.PlacedObject("b", bottle, (*xy, object_rest_z(bottle, tz)), 0.0)
        out = S.render(S.make_scene([o], T, cfg))
        box = S.visible_boxes(out.segmentation, 1, 20)[0][0]
        band = D.estimate_from_box(box, out.depth, out.intrinsics, out.T_world_cam, table_z=tz)
        foot = D.estimate_from_box(box, out.depth, out.intrinsics, out.T_world_cam, table_z=tz, centre_test="foot")
        assert band.top_z < tz + 0.21 - 0.005        # the failure the foot test exists for
        assert abs(foot.top_z - (tz + 0.21)) < 1e-3
        assert np.linalg.norm(foot.position - np.asarray(o.pos)) < 3e-3
        lo = L.localize("bottle", box, out.depth, out.intrinsics, out.T_world_cam, table_z=tz)
        assert np.linalg.norm(lo.position[:2] - np.asarray(o.pos)[:2]) < 3e-3 and abs(lo.height - 0.21) < 1e-3
    with pytest.raises(ValueError, match="centre_test"):
        D.estimate_from_box(box, out.depth, out.intrinsics, out.T_world_cam, centre_test="middle")


def test_bad_inputs_raise():
    k = C.kinect_v2_intrinsics(48, 64)
    depth = np.ones((48, 64), np.float32)
    T = np.eye(4)
    with pytest.raises(ValueError, match="fovy"):
        C.Intrinsics.from_fovy(0.0, 10, 10)
    with pytest.raises(ValueError, match="focal"):
        C.Intrinsics(-1, 1, 0, 0, 10, 10)
    with pytest.raises(ValueError, match="height"):
        C.Intrinsics(1, 1, 0, 0, 0, 10)
    with pytest.raises(ValueError, match="box"):
        D.object_position_from_box([0, 0, 10], depth, k, T)
    with pytest.raises(ValueError, match="x1 > x0"):
        D.object_position_from_box([10, 0, 5, 10], depth, k, T)
    with pytest.raises(ValueError, match="finite"):
        D.object_position_from_box([0, 0, np.nan, 10], depth, k, T)
    with pytest.raises(ValueError, match="outside"):
        D.object_position_from_box([100, 100, 120, 120], depth, k, T)
    with pytest.raises(ValueError, match="does not match"):
        D.object_position_from_box([0, 0, 10, 10], np.ones((10, 10), np.float32), k, T)
    with pytest.raises(TypeError, match="float"):
        D.object_position_from_box([0, 0, 10, 10], np.ones((48, 64), np.int32), k, T)
    with pytest.raises(ValueError, match="usable"):
        D.object_position_from_box([0, 0, 10, 10], np.zeros((48, 64), np.float32), k, T)
    with pytest.raises(ValueError, match="T_world_cam"):
        D.object_position_from_box([0, 0, 10, 10], depth, k, np.eye(3))
    with pytest.raises(ValueError, match="cam_xmat"):
        C.pose_from_mujoco(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="coincide"):
        C.look_at((0, 0, 1), (0, 0, 1))


def test_cube_touching_a_taller_neighbour_is_measured_from_its_own_face():
    """Scene 84 of seed 6161 (``pipeline_eval.py``): a 4.4 cm cube merges with a taller touching neighbour
    into one depth region whose top band still sits over the cube's box centre, so the plain band search
    measures the neighbour (position ~5 cm off, 2 cm too tall). ``localize`` for a cube accepts only a
    square face of a cube's size with the higher points beside it, and finds the cube's own top."""
    from jaxhand.perception import localize as L

    s = S.sample_scene(np.random.default_rng([6161, 84]))
    out = S.render(s)
    boxes, _ = S.visible_boxes(out.segmentation, len(s.objects), 30)
    k = next(i for i, o in enumerate(s.objects) if o.spec.kind == "cube")
    cube = s.objects[k]
    plain = D.estimate_from_box(boxes[k], out.depth, out.intrinsics, out.T_world_cam, table_z=s.table_z)
    assert np.linalg.norm(plain.position[:2] - np.asarray(cube.pos)[:2]) > 0.02     # the failure
    lo = L.localize("cube", boxes[k], out.depth, out.intrinsics, out.T_world_cam, table_z=s.table_z)
    assert np.linalg.norm(lo.position[:2] - np.asarray(cube.pos)[:2]) < 3e-3
    assert abs(lo.height - cube.spec.size[0]) < 2e-3 and L.plausible(lo, tol=0)


def test_xy_clusters_split_at_gaps_and_keep_rings_whole():
    """``_xy_clusters``: points on a 1 mm grid in two 3 cm squares 2 cm apart are two clusters (the larger
    first); a 4 cm rim ring (1 mm pitch) is one; the grid links points up to ~2.8 cells apart, not farther."""
    g = np.arange(0.0, 0.03, 0.001)
    sq = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    small = sq[sq[:, 0] < 0.02] + [0.05, 0.0]
    parts = D._xy_clusters(np.concatenate([small, sq]), 0.003)
    assert [len(p) for p in parts] == [len(sq), len(small)]
    assert parts[0].min() == len(small)          # indices into the input, the larger square second there
    t = np.arange(0.0, 2 * math.pi, 0.001 / 0.04)
    ring = 0.04 * np.stack([np.cos(t), np.sin(t)], -1)
    assert len(D._xy_clusters(ring, 0.003)) == 1
    pair = np.array([[0.0, 0.0], [0.0095, 0.0]])
    assert len(D._xy_clusters(pair, 0.003)) == 2


@pytest.mark.parametrize("seed, scene", [(4646, 78), (5757, 6)])
def test_cube_sharing_its_top_height_with_a_neighbour_is_measured_from_its_own_face(seed, scene):
    """Two objects whose tops lie at the same height share a top band: seed 4646 scene 78 of
    ``pipeline_eval.py``, a 6.3 cm cube's face and a ball's crown (the ball 6.3 cm tall, beside it); seed 5757
    scene 6, a 5.1 cm cube's face and the far rim of a 5.8 cm bowl in front of it. Taken whole, the band (or a
    lower one) is measured 1-6 cm off the cube (the failure: ``split_cell`` = 1 m keeps every band whole);
    split into its clusters in world x, y, the cube's own face is found."""
    from jaxhand.perception import localize as L

    s = S.sample_scene(np.random.default_rng([seed, scene]))
    out = S.render(s)
    boxes, _ = S.visible_boxes(out.segmentation, len(s.objects), 30)
    k = next(i for i, o in enumerate(s.objects) if o.spec.kind == "cube")
    cube = s.objects[k]
    args = (boxes[k], out.depth, out.intrinsics, out.T_world_cam)
    whole = D.estimate_from_box(*args, table_z=s.table_z, accept=L._cube_face(s.table_z), split_cell=1.0)
    assert np.linalg.norm(whole.position[:2] - np.asarray(cube.pos)[:2]) > 0.01        # the failure
    lo = L.localize("cube", *args, table_z=s.table_z)
    assert np.linalg.norm(lo.position[:2] - np.asarray(cube.pos)[:2]) < 3e-3
    assert abs(lo.height - cube.spec.size[0]) < 1e-3 and L.plausible(lo, tol=0)


def test_a_diagonal_piece_of_a_rim_is_not_taken_for_a_cube_face():
    """Seed 5757 scene 93: the shipped detector boxes a piece of a bowl's rim (the bowl 5.5 cm tall, mostly
    outside the box) as a cube, and the rim's band inside the box, split from the rest, runs diagonally: its
    axis-aligned extent is square (what the cube-face test measured) while its minimum-area rectangle is 1.7 x
    7.9 cm. It is no cube face; the scene's cube, half hidden behind a ball, is found in the detector's other
    cube box."""
    from jaxhand.perception import localize as L

    s = S.sample_scene(np.random.default_rng([5757, 93]))
    out = S.render(s)
    bowl = next(o for o in s.objects if o.spec.kind == "bowl" and o.pos[1] > 0.1)
    cube = next(o for o in s.objects if o.spec.kind == "cube")
    args = (out.depth, out.intrinsics, out.T_world_cam)
    rim = L.localize("cube", [271.3, 139.8, 300.4, 183.9], *args, table_z=s.table_z)
    assert abs(rim.height - bowl.spec.params["height"]) < 2e-3          # the band is the rim's
    assert not L.plausible(rim)
    lo = L.localize("cube", [268.2, 190.8, 319.8, 256.7], *args, table_z=s.table_z)
    assert np.linalg.norm(lo.position[:2] - np.asarray(cube.pos)[:2]) < 8e-3
    assert abs(lo.height - cube.spec.size[0]) < 1e-3 and L.plausible(lo, tol=0)
