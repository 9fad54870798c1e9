"""jaxhand.world.randomization and jaxhand.world.distractors: the default world's scenes are the recorded ones (every
knob that is off draws nothing), each knob changes what it should, distractors are rendered obstacles labelled
background, bad ranges fail naming their field, the randomized preset behind ``render-dataset --world``."""
import dataclasses
import hashlib
import json
import os

import cv2
import mujoco
import numpy as np
import pytest

from jaxhand.app import cli
from jaxhand.perception import dataset
from jaxhand.world import camera as C
from jaxhand.world import distractors as D
from jaxhand.world import randomization as R
from jaxhand.world import scene as S
from jaxhand.world.objects import _PALETTES, CLASSES, ObjectSpec, object_rest_z, sample_object
from model_fingerprint import fingerprint

# Fingerprints of scenes and dataset items drawn by the code before Randomization existed (the sampler's
# literals): sample_scene(default_rng([7, i]), small_config(48, 64)) for i < 4, with a hand (default_rng(11)),
# and scene 0 of tabletop-v1 (seed 2029, 424 x 512); the compiled model (tests/model_fingerprint.py: every
# numeric field of the MjModel, its names and render settings) fixes what every renderer draws. Recorded from
# the models the XML-string builders compiled (d63f2bc).
SCENE_PINS = ["00d6f6dcc08c98c3", "c55ab6ca84c3d856", "7897a0f3ead3b010", "b005ae86eb80cc26"]
HAND_PIN = "9c93fc617eacd986"
BENCHMARK_PIN = "87610271ed00e112"
# Items 0-2 of DatasetConfig(seed=3, 48 x 64, min_area=8) and item 1 with the kinect_v2 sensor: image, depth,
# camera file and annotations, as this renderer drew them.
PIN_RENDERER = "llvmpipe (LLVM 15.0.6, 256 bits) | 4.5 (Compatibility Profile) Mesa 22.3.6"
ITEM_PINS = ["a0f1bf529957911d", "8140a3e78adf35bc", "c4e097ae97e3ed84"]
KINECT_ITEM_PIN = "0073cd6f55d58e27"


def _sha(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p if isinstance(p, bytes) else np.ascontiguousarray(p).tobytes())
    return h.hexdigest()[:16]


def _scene_pin(sc) -> str:
    return _sha(fingerprint(S.build_model(sc)).encode(), repr(sc.arm_qpos).encode(),
                np.asarray(sc.camera_pose, np.float64))


def _item_pin(i, cfg, out) -> str:
    rec = dataset.render_item(i, cfg, out)
    stem = f"{i:06d}"
    rgb = cv2.imread(os.path.join(out, "images", stem + ".png"), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(os.path.join(out, "depth", stem + ".png"), cv2.IMREAD_UNCHANGED)
    with open(os.path.join(out, "camera", stem + ".json"), "rb") as f:
        cam = f.read()
    return _sha(rgb, depth, cam, json.dumps(rec["annotations"], sort_keys=True).encode())


def _gl_renderer() -> str | None:
    try:
        from OpenGL import GL

        m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size="1"/></worldbody></mujoco>')
        r = mujoco.Renderer(m, 16, 16)
        try:
            return f"{GL.glGetString(GL.GL_RENDERER).decode()} | {GL.glGetString(GL.GL_VERSION).decode()}"
        finally:
            r.close()
    except Exception:
        return None


def _with(cfg=None, **knobs) -> S.SceneConfig:
    cfg = S.small_config(48, 64) if cfg is None else cfg
    return dataclasses.replace(cfg, randomization=dataclasses.replace(cfg.randomization, **knobs))


def _item_dir(tmp_path) -> str:
    for sub in ("images", "depth", "camera", "annotations"):
        os.makedirs(tmp_path / sub, exist_ok=True)
    return str(tmp_path)


# ----------------------------------------------------------------------------------------------------------
# The default world


def test_default_world_draws_the_recorded_scenes():
    """Machine-independent: the compiled model, arm pose and camera pose of default-config scenes are the recorded
    ones."""
    cfg = S.small_config(48, 64)
    assert [_scene_pin(S.sample_scene(np.random.default_rng([7, i]), cfg)) for i in range(4)] == SCENE_PINS
    sc = S.sample_scene(np.random.default_rng(11), cfg, hand_xml="<mujoco><worldbody/></mujoco>")
    assert _scene_pin(sc) == HAND_PIN
    assert _scene_pin(S.sample_scene(np.random.default_rng([2029, 0]), S.world_config("default"))) == BENCHMARK_PIN
    assert S.default_config().randomization == R.DEFAULT and dataset.DatasetConfig().scene.randomization == R.DEFAULT


def test_default_dataset_items_are_the_recorded_renders(tmp_path):
    """Images, depth, camera files and annotations of default-config items, bit for bit, on the renderer that
    recorded them (other OpenGL implementations draw other edge pixels from the same MJCF)."""
    renderer = _gl_renderer()
    if renderer != PIN_RENDERER:
        pytest.skip(f"pins were recorded on {PIN_RENDERER!r}, this is {renderer!r}")
    out = _item_dir(tmp_path)
    cfg = dataset.DatasetConfig(n=3, seed=3, height=48, width=64, min_area=8)
    assert [_item_pin(i, cfg, out) for i in range(3)] == ITEM_PINS
    assert _item_pin(1, dataclasses.replace(cfg, sensor="kinect_v2"), out) == KINECT_ITEM_PIN


def test_knobs_that_are_off_draw_nothing():
    """A certain floor texture and zero probabilities draw no number: the rest of the scene is the default's.
    Light colours are drawn after the default world's numbers, so they leave objects, camera and lights' placement
    as they were."""
    rng = lambda: np.random.default_rng([7, 1])  # noqa: E731
    base = S.sample_scene(rng(), S.small_config(48, 64))
    plain = S.sample_scene(rng(), _with(floor_texture_p=(1.0, 0.0, 0.0, 0.0), p_table_random_colour=0.0))
    assert plain.appearance.floor_texture == "none"
    assert dataclasses.replace(plain.appearance, floor_texture="checker") == base.appearance
    assert plain.objects == base.objects and plain.arm_qpos == base.arm_qpos
    warm = S.sample_scene(rng(), _with(light_temperature_k=(2700.0, 2700.0)))
    assert warm.objects == base.objects and np.array_equal(warm.camera_pose, base.camera_pose)
    assert warm.appearance.lights == base.appearance.lights
    assert warm.appearance.light_rgb == (R.blackbody_rgb(2700.0),) * len(base.appearance.lights)


# ----------------------------------------------------------------------------------------------------------
# Each knob


def test_blackbody_colours():
    warm, white, cool = R.blackbody_rgb(2700), R.blackbody_rgb(6500), R.blackbody_rgb(9000)
    assert warm[0] == 1.0 and warm[0] > warm[1] > warm[2] > 0.2
    assert min(white) > 0.93
    assert cool[2] == 1.0 and cool[0] < cool[1] < 1.0
    blue = [R.blackbody_rgb(t)[2] for t in (2000, 3000, 4000, 5000, 6000)]
    assert blue == sorted(blue)
    with pytest.raises(ValueError, match="colour temperature"):
        R.blackbody_rgb(1000)


def test_light_colour_changes_the_rgb_not_the_labels():
    """Lights of 2000 K (no ambient, no headlight) against white ones on the same scene: redder pixels, the same
    depth and segmentation."""
    dark = dict(ambient=(0.0, 0.0), headlight=(0.0, 0.0))
    white = S.render(S.sample_scene(np.random.default_rng([7, 2]), _with(**dark)))
    warm = S.render(S.sample_scene(np.random.default_rng([7, 2]), _with(light_temperature_k=(2000.0, 2000.0), **dark)))
    np.testing.assert_array_equal(white.segmentation, warm.segmentation)
    np.testing.assert_array_equal(white.depth, warm.depth)
    lit = white.rgb.astype(float).sum(-1) > 30
    red_over_blue = lambda o: o.rgb[lit][:, 0].astype(float).sum() / (o.rgb[lit][:, 2].sum() + 1.0)  # noqa: E731
    assert lit.sum() > 100 and red_over_blue(warm) > 2 * red_over_blue(white)


def test_object_and_table_colour_knobs():
    palette = np.asarray(_PALETTES["cube"])
    plain = sample_object("cube", np.random.default_rng(0), colour_jitter=0.0)
    assert np.min(np.abs(palette - plain.rgba[:3]).sum(1)) == 0.0
    free = [sample_object("cube", np.random.default_rng(i), colour_jitter=0.0, p_random_colour=1.0) for i in range(8)]
    assert all(np.min(np.abs(palette - s.rgba[:3]).sum(1)) > 1e-6 for s in free)
    cups = [sample_object("cup", np.random.default_rng(i), texture_p=(0, 1, 0, 0)) for i in range(4)]
    assert {c.texture for c in cups} == {"checker"}
    for i in range(4):
        app = S.sample_scene(np.random.default_rng(i), _with(table_jitter=0.0)).appearance
        assert tuple(app.table_rgb) in R.TABLE_PALETTE
        app = S.sample_scene(np.random.default_rng(i), _with(table_jitter=0.0, p_table_random_colour=1.0)).appearance
        assert tuple(app.table_rgb) not in R.TABLE_PALETTE
    sc = S.sample_scene(np.random.default_rng(0), _with(p_object_random_colour=1.0, object_colour_jitter=0.0))
    assert all(np.min(np.abs(np.asarray(_PALETTES[o.spec.kind]) - o.spec.rgba[:3]).sum(1)) > 1e-6 for o in sc.objects)


def test_background_and_light_ranges_are_respected():
    cfg = _with(floor_grey=(0.7, 0.7), floor_jitter=0.0, wall_grey=(0.1, 0.1), wall_jitter=0.0, light_z=(2.0, 2.0),
                light_intensity=(0.5, 0.5), ambient=(0.2, 0.2), headlight=(0.0, 0.0), light_aim_jitter=0.0,
                floor_texture_p=(0.0, 0.0, 1.0, 0.0))
    for i in range(3):
        app = S.sample_scene(np.random.default_rng(i), cfg).appearance
        assert app.floor_rgb == pytest.approx((0.7,) * 3) and app.wall_rgb == pytest.approx((0.1,) * 3)
        assert app.floor_texture == "noise" and app.ambient == 0.2 and app.headlight == 0.0
        for pos, d, df in app.lights:
            assert pos[2] == 2.0 and df == 0.5
            # aimed at the table centre: the ray from pos along d meets the table top at (0, 0)
            t = (cfg.table_height - pos[2]) / d[2]
            np.testing.assert_allclose(np.asarray(pos[:2]) + t * np.asarray(d[:2]), 0.0, atol=1e-12)


# ----------------------------------------------------------------------------------------------------------
# Distractors


def _distractor_scenes(n=4, seed=0, k=5):
    cfg = _with(num_distractors=(k, k))
    return [S.sample_scene(np.random.default_rng([seed, i]), cfg) for i in range(n)]


def test_distractors_stand_on_the_table_apart_from_objects_and_are_no_class():
    """MuJoCo's distances: every distractor touches the table top and keeps CLEARANCE from objects and other
    distractors (its collision geometry); each shape keeps the proportions that no class has."""
    shapes = set()
    for sc in _distractor_scenes():
        assert len(sc.distractors) >= 3
        m = S.build_model(sc)
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        table, fromto = m.geom("table_top").id, np.zeros(6)
        col = lambda name: [g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body(name).id  # noqa: E731
                            and (m.geom_contype[g] or m.geom_conaffinity[g])]
        objs = [g for o in sc.objects for g in col(o.name)]
        for k, dd in enumerate(sc.distractors):
            shapes.add(dd.shape)
            (g,) = col(dd.name)
            assert abs(mujoco.mj_geomDistance(m, d, g, table, 0.05, fromto)) < 2e-3
            assert min(mujoco.mj_geomDistance(m, d, g, o, 0.5, fromto) for o in objs) > 0.0
            for other in sc.distractors[:k]:
                assert mujoco.mj_geomDistance(m, d, g, col(other.name)[0], 0.5, fromto) > 0.0
            hx, hy, hz = dd.half_extents
            assert dd.pos[2] == pytest.approx(sc.table_z + hz)
            if dd.shape == "box":
                assert hz <= 0.6 * min(hx, hy)                # a slab, never a cube
            elif dd.shape == "cylinder":
                assert hx == hy and hz <= 0.3 * hx            # a puck: lower than a bowl, no can
            elif dd.shape == "ellipsoid":
                assert hy <= 0.75 * hx and hz <= hy           # an egg lying down, never a ball
            else:
                assert hz <= 0.004
    assert shapes == set(R.DISTRACTOR_SHAPES)


def test_distractors_are_rendered_background_and_occlude():
    """A distractor shows in the RGB and depth, labels background, and an object behind it loses exactly the
    pixels it covers; the object's projected box and its label set are otherwise unchanged."""
    cfg = S.small_config(96, 128)
    tz = cfg.table_height
    cube = ObjectSpec("cube", (0.06,), rgba=(0.9, 0.1, 0.1, 1.0))
    obj = S.PlacedObject("obj0", cube, (0.0, 0.0, object_rest_z(cube, tz)), 0.0)
    wall = D.Distractor("distractor0", "box", (0.05, 0.008, 0.03), (0.0, -0.09, tz + 0.03), 0.0,
                        (0.1, 0.8, 0.2, 1.0), (0.1, 0.1, 0.1, 1.0))
    T = C.look_at(eye=(0.0, -0.3, tz + 0.15), target=(0.0, 0.0, tz + 0.02))
    bare, cluttered = S.make_scene([obj], T, cfg), S.make_scene([obj], T, cfg, distractors=[wall])
    with S.SceneRenderer(bare) as r:
        a = r.render()
        proj_a = S.projected_boxes(r.model, r.data, bare, a.intrinsics, a.T_world_cam)
    with S.SceneRenderer(cluttered) as r:
        b = r.render()
        proj_b = S.projected_boxes(r.model, r.data, cluttered, b.intrinsics, b.T_world_cam)
        assert S.geom_labels(r.model, cluttered)[r.model.geom("distractor0_geom").id] == S.SEG_BACKGROUND
    np.testing.assert_array_equal(proj_a, proj_b)
    assert set(np.unique(b.segmentation)) <= {S.SEG_BACKGROUND, 0}
    lost = (a.segmentation == 0) & (b.segmentation != 0)
    assert lost.sum() > 50 and not np.any(b.segmentation[a.segmentation != 0] == 0)   # it only loses pixels
    assert np.all(b.depth[lost] < a.depth[lost] - 0.05)                                # to something in front
    shown = np.any(a.rgb != b.rgb, -1)
    assert shown.sum() > lost.sum() and np.all(b.rgb[lost][:, 1] > b.rgb[lost][:, 0])  # green where it hides red


def test_distractors_are_never_annotated(tmp_path):
    cfg = dataset.DatasetConfig(n=3, seed=1, height=64, width=80, min_area=8,
                                scene=_with(S.default_config(), num_distractors=(4, 4)))
    dataset.render_dataset(str(tmp_path), cfg, progress=False)
    n_distractors = 0
    for i in range(3):
        with open(tmp_path / "camera" / f"{i:06d}.json") as f:
            cam = json.load(f)
        n_distractors += len(cam["distractors"])
        assert all(d["shape"] in R.DISTRACTOR_SHAPES for d in cam["distractors"])
    anns = []
    for s in dataset.SPLITS:
        with open(tmp_path / "annotations" / f"{s}.json") as f:
            anns += json.load(f)["annotations"]
    cams = {}
    for a in anns:
        cam = cams.setdefault(a["image_id"], json.load(open(tmp_path / "camera" / f"{a['image_id'] - 1:06d}.json")))
        o = cam["objects"][a["object_index"]]
        assert o["annotated"] and a["category_id"] == o["category_id"] and 1 <= a["category_id"] <= len(CLASSES)
    assert n_distractors >= 9
    assert len(anns) == sum(o["annotated"] for c in cams.values() for o in c["objects"])


def test_distractor_scene_with_a_hand_compiles_for_mjx():
    from mujoco import mjx
    from mujoco.mjx._src import collision_driver

    from jaxhand import paper_hand
    from jaxhand.world import mjcf

    sc = S.sample_scene(np.random.default_rng(3), _with(num_distractors=(6, 6)), hand_xml=mjcf.hand_spec(paper_hand()),
                        arm_qpos=(0.0, 0.45, -0.2, 0.0, 0.9, 0.0))
    m = S.build_model(sc)
    mjx.put_model(m)
    assert all(collision_driver.has_collision_fn(mujoco.mjtGeom(m.geom_type[a]), mujoco.mjtGeom(m.geom_type[b]))
               for a, b, _ in collision_driver.geom_pairs(m))


# ----------------------------------------------------------------------------------------------------------
# Validation, determinism, the preset


@pytest.mark.parametrize("field, value", [
    ("table_palette", ((1.2, 0.0, 0.0),)), ("table_palette", ()), ("p_table_random_colour", 1.5),
    ("table_jitter", -0.1), ("table_texture_p", (0.5, 0.5, 0.5, 0.0)), ("floor_texture_p", (1.0,)),
    ("floor_grey", (0.6, 0.2)), ("wall_grey", (0.5, 1.5)), ("light_z", (-1.0, 2.0)), ("light_x", (0.0,)),
    ("light_intensity", (-0.1, 0.5)), ("light_temperature_k", (500.0, 6500.0)), ("ambient", (0.1, float("nan"))),
    ("headlight", (0.5, 0.1)), ("light_aim_jitter", float("inf")), ("object_colour_jitter", -1.0),
    ("p_object_random_colour", -0.1), ("object_texture_p", (0.25,) * 3), ("num_distractors", (3, 1)),
    ("num_distractors", (0.5, 2)), ("distractor_shapes", ("box", "ball")), ("distractor_half_size", (0.0, 0.05)),
    ("distractor_half_size", (0.02, 0.5)),
])
def test_bad_ranges_name_their_field(field, value):
    bad = _with(**{field: value})
    with pytest.raises(ValueError, match=f"randomization.{field}"):
        bad.validate()
    with pytest.raises(ValueError, match=f"randomization.{field}"):
        dataset.DatasetConfig(scene=bad).validate()


def test_other_bad_inputs():
    with pytest.raises(ValueError, match="distractor_shapes is empty"):
        _with(num_distractors=(0, 1), distractor_shapes=()).validate()
    with pytest.raises(ValueError, match="num_lights"):
        dataclasses.replace(S.small_config(), num_lights=(2, 1)).validate()
    with pytest.raises(ValueError, match="p_random_colour"):
        sample_object("cube", np.random.default_rng(0), p_random_colour=2.0)
    with pytest.raises(ValueError, match="texture_p"):
        sample_object("cube", np.random.default_rng(0), texture_p=(1.0,))
    with pytest.raises(ValueError, match="light_rgb"):
        dataclasses.replace(S.make_scene([], np.eye(4)).appearance, light_rgb=((1.0, 1.0, 1.0),) * 2)
    with pytest.raises(ValueError, match="unknown distractor shape"):
        D.Distractor("d", "ball", (0.01,) * 3, (0, 0, 0), 0.0, (1, 1, 1, 1), (1, 1, 1, 1))
    with pytest.raises(ValueError, match="unknown world"):
        S.world_config("mars")
    sc = S.sample_scene(np.random.default_rng(0), _with(num_distractors=(1, 1)))
    with pytest.raises(ValueError, match="unique"):
        S.make_scene(sc.objects, sc.camera_pose, distractors=[dataclasses.replace(sc.distractors[0], name="obj0")])


def test_randomized_world_is_deterministic_and_varies():
    cfg = dataclasses.replace(S.randomized_config(), camera=S.small_config(48, 64).camera)
    a, b = (S.sample_scene(np.random.default_rng([4, 0]), cfg) for _ in range(2))
    assert a.xml == b.xml and a.distractors == b.distractors
    ra, rb = S.render(a), S.render(b)
    np.testing.assert_array_equal(ra.rgb, rb.rgb)
    np.testing.assert_array_equal(ra.segmentation, rb.segmentation)
    scenes = [S.sample_scene(np.random.default_rng([4, i]), cfg) for i in range(12)]
    assert len({s.xml for s in scenes}) == 12
    assert sum(len(s.distractors) for s in scenes) >= 12
    assert all(s.appearance.light_rgb and len(s.appearance.light_rgb) == len(s.appearance.lights) for s in scenes)


def test_render_dataset_world_option(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli.main(["render-dataset", "--help"])
    assert "--world {default,randomized}" in " ".join(capsys.readouterr().out.split())
    out = str(tmp_path / "ds")
    rc = cli.main(["render-dataset", "--out", out, "--n", "2", "--seed", "5", "--height", "32", "--width", "40",
                   "--workers", "1", "--sensor", "ideal", "--world", "randomized", "--quiet"])
    assert rc == 0
    capsys.readouterr()
    with open(os.path.join(out, "meta.json")) as f:
        scene_cfg = json.load(f)["config"]["scene"]
    want = json.loads(json.dumps(dataclasses.asdict(S.randomized_config())))
    assert scene_cfg == want and scene_cfg["randomization"]["num_distractors"] == [0, 5]
    with pytest.raises(SystemExit) as e:
        cli.main(["render-dataset", "--out", out, "--n", "1", "--world", "mars"])
    assert e.value.code == 2
