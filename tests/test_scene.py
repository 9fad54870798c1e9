"""jaxhand.world.scene: randomized placements (no overlaps, resting on the table, touching and occluding pairs),
rendering outputs, visible boxes, the hand on the wrist mount. References: MuJoCo's own geometry and
kinematics, NumPy loops written here."""
import math

import mujoco
import numpy as np
import pytest

from jaxhand.world import camera as C
from jaxhand.world import scene as S

TOY_HAND = """<mujoco model="toyhand"><worldbody>
  <body name="palm"><geom name="palm_geom" type="box" size="0.04 0.05 0.01" rgba="0.9 0.7 0.6 1"/>
    <body name="finger" pos="0.05 0 0"><joint name="knuckle" axis="0 1 0" range="0 1.5"/>
      <geom type="capsule" fromto="0 0 0 0.05 0 0" size="0.008"/><site name="tip" pos="0.05 0 0"/></body>
  </body></worldbody>
  <actuator><position name="knuckle_servo" joint="knuckle" kp="5"/></actuator></mujoco>"""


def _scenes(n=8, seed=0, cfg=None):
    cfg = S.small_config() if cfg is None else cfg
    return [S.sample_scene(np.random.default_rng([seed, i]), cfg) for i in range(n)]


def _object_geoms(m, name):
    b = m.body(name).id
    return [g for g in range(m.ngeom) if m.geom_bodyid[g] == b and (m.geom_contype[g] or m.geom_conaffinity[g])]


def test_sampling_is_deterministic():
    a = S.sample_scene(np.random.default_rng(3), S.small_config())
    b = S.sample_scene(np.random.default_rng(3), S.small_config())
    c = S.sample_scene(np.random.default_rng(4), S.small_config())
    assert a.xml == b.xml and a.xml != c.xml
    np.testing.assert_array_equal(a.camera_pose, b.camera_pose)


def test_placements_rest_on_table_without_overlap_and_some_touch():
    """MuJoCo's signed distances between collision geoms: objects never interpenetrate, every object
    stands on the table top, and touching pairs (< 4 mm apart) occur."""
    min_pair = []
    for sc in _scenes(10):
        m = S.build_model(sc)
        d = S.initial_data(m, sc)
        table = m.geom("table_top").id
        geoms = [_object_geoms(m, o.name) for o in sc.objects]
        fromto = np.zeros(6)
        for i, gi in enumerate(geoms):
            # Resting: the lowest collision geom touches the table top (within 0.5 mm).
            dist_table = min(mujoco.mj_geomDistance(m, d, g, table, 0.05, fromto) for g in gi)
            assert abs(dist_table) < 5e-4, (sc.objects[i].spec.kind, dist_table)
            assert sc.objects[i].pos[2] == pytest.approx(sc.table_z + S.object_half_extents(sc.objects[i].spec)[2])
            for j in range(i):
                dd = min(mujoco.mj_geomDistance(m, d, g1, g2, 0.5, fromto) for g1 in gi for g2 in geoms[j])
                assert dd > -1e-4, (sc.objects[i].spec.kind, sc.objects[j].spec.kind, dd)
                min_pair.append(dd)
    assert np.sum(np.array(min_pair) < 4e-3) >= 3


def test_render_outputs_and_occlusion():
    cfg = S.small_config(96, 128)
    occluded = 0
    for sc in _scenes(4, seed=1, cfg=cfg):
        out = S.render(sc)
        assert out.rgb.shape == (96, 128, 3) and out.rgb.dtype == np.uint8
        assert out.depth.shape == (96, 128) and out.depth.dtype == np.float32
        assert out.segmentation.shape == (96, 128) and out.segmentation.dtype == np.int32
        assert out.rgb.std() > 5
        labels = set(np.unique(out.segmentation).tolist())
        assert labels <= set(range(len(sc.objects))) | {S.SEG_BACKGROUND}
        np.testing.assert_allclose(out.T_world_cam, sc.camera_pose, atol=1e-6)
        assert out.intrinsics == sc.intrinsics
        # Object pixels: depth equals the z of the unprojected point in the camera frame, and that point
        # lies within the object's bounding sphere.
        pts, valid = C.depth_to_points(out.depth, out.intrinsics, out.T_world_cam)
        for i, o in enumerate(sc.objects):
            mask = out.segmentation == i
            if not mask.any():
                continue
            assert valid[mask].all()
            r = np.linalg.norm(S.object_half_extents(o.spec, visual=True))
            assert np.all(np.linalg.norm(pts[mask] - np.asarray(o.pos), axis=1) < r + 5e-3)
        boxes, areas = S.visible_boxes(out.segmentation, len(sc.objects))
        for i in range(len(sc.objects)):
            for j in range(i):
                if areas[i] and areas[j]:
                    iw = min(boxes[i, 2], boxes[j, 2]) - max(boxes[i, 0], boxes[j, 0])
                    ih = min(boxes[i, 3], boxes[j, 3]) - max(boxes[i, 1], boxes[j, 1])
                    occluded += iw > 0 and ih > 0
    assert occluded >= 1  # overlapping visible boxes, as in the paper's crowded scenes


def test_visible_boxes_against_loop_reference():
    rng = np.random.default_rng(0)
    seg = rng.integers(-1, 3, (20, 30)).astype(np.int32)
    seg[:, :] = -1
    seg[2:5, 7:12] = 0
    seg[10, 3] = 1
    seg[15:18, 20:29] = 2
    seg[16, 20] = -2
    boxes, areas = S.visible_boxes(seg, 4, min_area=2)
    for i in range(4):
        ys, xs = [], []
        for y in range(20):
            for x in range(30):
                if seg[y, x] == i:
                    ys.append(y)
                    xs.append(x)
        if len(ys) >= 2:
            np.testing.assert_array_equal(boxes[i], [min(xs), min(ys), max(xs) + 1, max(ys) + 1])
            assert areas[i] == len(ys)
        else:
            assert areas[i] == 0 and not boxes[i].any()
    with pytest.raises(ValueError, match="2-D integer"):
        S.visible_boxes(seg.astype(np.float32), 3)


def _rot(axis, a):
    c, s = math.cos(a), math.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_hand_attached_to_wrist_mount():
    cfg = S.small_config(96, 128)
    q = (0.02, 0.4, -0.22, 0.3, 0.7, -0.2)
    sc = S.sample_scene(np.random.default_rng(2), cfg, hand_xml=TOY_HAND, arm_qpos=q)
    m = S.build_model(sc)
    assert m.joint(S.HAND_PREFIX + "knuckle").id >= 0
    assert m.actuator(S.HAND_PREFIX + "knuckle_servo").id >= 0
    for n in S.ARM_JOINTS:
        assert m.actuator(n + "_servo").id >= 0
    d = S.initial_data(m, sc)
    palm = m.body(S.HAND_PREFIX + "palm").id
    # Reference: base + slides, R = Rz(yaw) Ry(pitch) Rx(roll).
    np.testing.assert_allclose(d.xpos[palm], np.asarray(cfg.arm_base) + q[:3], atol=1e-9)
    R = _rot("z", q[3]) @ _rot("y", q[4]) @ _rot("x", q[5])
    np.testing.assert_allclose(d.xmat[palm].reshape(3, 3), R, atol=1e-9)
    # The servos hold the pose under gravity.
    for _ in range(200):
        mujoco.mj_step(m, d)
    np.testing.assert_allclose(d.xpos[palm], np.asarray(cfg.arm_base) + q[:3], atol=2e-3)
    with S.SceneRenderer(sc, m) as r:
        out = r.render()
    assert (out.segmentation == S.SEG_HAND).sum() > 10
    with pytest.raises(ValueError, match="hand_xml"):
        S.build_model(S.sample_scene(np.random.default_rng(2), cfg, hand_xml="<mujoco><worldbody>"))


def test_config_validation():
    with pytest.raises(ValueError, match="num_objects"):
        S.sample_scene(np.random.default_rng(0), S.SceneConfig(num_objects=(3, 1)))
    with pytest.raises(ValueError, match="kind"):
        S.sample_scene(np.random.default_rng(0), S.SceneConfig(kinds=("chair",)))
    with pytest.raises(ValueError, match="p_touch"):
        S.sample_scene(np.random.default_rng(0), S.SceneConfig(p_touch=0.8, p_occlude=0.5))
    with pytest.raises(TypeError, match="Generator"):
        S.sample_scene(0)
    with pytest.raises(ValueError, match="arm_qpos"):
        S.sample_scene(np.random.default_rng(0), hand_xml=TOY_HAND, arm_qpos=(0, 0))
    with pytest.raises(ValueError, match="unique"):
        sc = S.sample_scene(np.random.default_rng(0), S.small_config())
        S.make_scene([sc.objects[0], sc.objects[0]], sc.camera_pose)


def test_paper_hand_in_scene_compiles_and_mjx_accepts_it():
    from mujoco import mjx

    from jaxhand.world import mjcf
    from jaxhand import paper_hand

    hand = paper_hand()
    sc = S.sample_scene(np.random.default_rng(7), S.small_config(), hand_xml=mjcf.hand_spec(hand),
                        arm_qpos=(0.0, 0.45, -0.2, 0.0, 0.9, 0.0))
    m = S.build_model(sc)
    for n in hand.joint_names:
        assert m.joint(S.HAND_PREFIX + n).id >= 0
    mjx.put_model(m)  # every colliding pair (hand, objects, table, floor) is one MJX implements
    with S.SceneRenderer(sc, m) as r:
        out = r.render()
    assert (out.segmentation == S.SEG_HAND).sum() > 10


def test_projected_boxes_bound_the_visible_pixels():
    """The segmentation render against the geometry: every object's visible box lies inside the projection
    of its rendered geoms (within the pixel grid's half pixel), the projection lies inside the projected
    corners of the object's visual bounding box (an outer bound computed from the spec alone), and objects
    that nothing hides and the image does not cut off fill their projection to within a pixel."""
    cfg = S.small_config(120, 160)
    tight = 0
    for sc in _scenes(10, seed=4, cfg=cfg):
        with S.SceneRenderer(sc) as r:
            out = r.render()
            proj = S.projected_boxes(r.model, r.data, sc, out.intrinsics, out.T_world_cam)
        boxes, areas = S.visible_boxes(out.segmentation, len(sc.objects))
        T_cam_world = C.invert_pose(out.T_world_cam)
        for i, o in enumerate(sc.objects):
            e = S.object_half_extents(o.spec, visual=True)
            corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * e
            c, s = math.cos(o.yaw), math.sin(o.yaw)
            world = np.asarray(o.pos) + corners @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
            uv, _ = C.project(C.transform_points(T_cam_world, world), out.intrinsics)
            outer = np.r_[uv.min(0), uv.max(0)]
            assert np.all(proj[i, :2] >= outer[:2] - 1e-6) and np.all(proj[i, 2:] <= outer[2:] + 1e-6)
            if not areas[i]:
                continue
            assert np.all(boxes[i, :2] >= np.floor(proj[i, :2])) and np.all(boxes[i, 2:] <= np.ceil(proj[i, 2:]))
            inside_image = proj[i, 0] > 1 and proj[i, 1] > 1 and proj[i, 2] < 159 and proj[i, 3] < 119
            others = [j for j in range(len(sc.objects)) if j != i and areas[j]]
            alone = all(min(proj[i, 2], proj[j, 2]) < max(proj[i, 0], proj[j, 0])
                        or min(proj[i, 3], proj[j, 3]) < max(proj[i, 1], proj[j, 1]) for j in others)
            if inside_image and alone:
                np.testing.assert_allclose(boxes[i], proj[i], atol=1.0)
                tight += 1
    assert tight >= 3


def test_segmentation_pass_renders_without_multisampling():
    """The ID render has its own context with offsamples 0 (a multisampled one blends two geoms' ID colours
    into a third's at edges on GPUs that honour it); the colour render keeps the model's antialiasing, and
    the model is left as it was."""
    sc = _scenes(1, seed=2)[0]
    with S.SceneRenderer(sc) as r:
        assert r._seg_renderer._mjr_context.offSamples == 0
        assert r._renderer._mjr_context.offSamples == r.model.vis.quality.offsamples == 4
        out = r.render()
    assert out.segmentation.max() >= 0
