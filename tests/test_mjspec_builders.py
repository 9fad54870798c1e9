"""The MjSpec builders (jaxhand.world.objects / distractors / scene / mjcf, jaxhand.sim.model) compile the recorded
models: scenes of tabletop-v1's default and randomized worlds (small and full size, with and without a hand), the
validation models of a cube, a cup, a bottle among obstacles and static boxes, and of two hands, the standalone and
mounted hands, every object kind with every texture. References: PINS, fingerprints (tests/model_fingerprint.py:
every numeric field of the MjModel, its names and render settings) of the models that the MJCF-string builders
compiled (d63f2bc); and, independently, the model MuJoCo compiles from the spec's own MJCF text (``to_xml``,
which writes 6 significant digits, so that comparison has a tolerance)."""
import mujoco
import numpy as np
import pytest

from jaxhand import sim
from jaxhand.kinematics.hand import paper_hand
from jaxhand.world import mjcf
from jaxhand.world import objects as O
from jaxhand.world import scene as S
from model_fingerprint import fields, fingerprint

PINS = {
    "scene_small_0": "f85fd7f205fcbcac",
    "scene_small_1": "f6644555fedf4ddd",
    "scene_small_2": "543fc782c59708e3",
    "scene_small_3": "7a1e55239b1b6dd6",
    "scene_full_0": "f85fd7f205fcbcac",   # the same model as small_0: 48 x 64 and 424 x 512 share the 640 x 480 buffer
    "scene_full_1": "f6644555fedf4ddd",
    "scene_benchmark": "b41064c511f7c700",
    "scene_randomized_0": "2d0457a0e7032a79",
    "scene_randomized_1": "d2441245a8d4d22e",
    "scene_randomized_2": "d215300a45b7c595",
    "scene_hand_small": "216fb1a726bb59cb",
    "scene_hand_randomized": "42ae2976cdd45e00",
    "scene_empty_hand": "e8891784fe1227ba",
    "validation_cube_mjx": "d96b9492de39b078",
    "validation_cube_c": "529682e150bba94b",
    "validation_cup_mjx": "aec90b44e50fa4f9",
    "validation_cup_c": "a7d689c736051095",
    "validation_bottle_obstacles_mjx": "1640250dfa08d49f",
    "validation_bottle_obstacles_c": "836cee7fe90e06e1",
    "validation_bimanual_mjx": "3ee201936ebffb13",
    "validation_bimanual_c": "ef030afebb149ead",
    "hand_right": "c70b3c02ed9b192f",
    "hand_left_prefixed_no_self": "59585818d1478f97",
    "hand_mounted": "e3cee0736a08d72b",
    "hand_mounted_left_prefixed": "d487a2467cedd361",
    "object_cube_none": "78b621c7a90b39d3",
    "object_cube_checker": "ac549ca5bf6e9c52",
    "object_cube_gradient": "99410dcea7082cf4",
    "object_cube_noise": "4d582679a38e4fdd",
    "object_cup_none": "ef2a72d5dd9d7731",
    "object_cup_checker": "7b833ffb9d85dc3b",
    "object_cup_gradient": "85f84575b22c7835",
    "object_cup_noise": "d506c6af8a4c4376",
    "object_bowl_none": "ef121561baebd290",
    "object_bowl_checker": "881a48d879d0a5f2",
    "object_bowl_gradient": "abc1b9f279db75f0",
    "object_bowl_noise": "a6be576926e6e678",
    "object_bottle_none": "57c500928c04fc66",
    "object_bottle_checker": "7affc188d32f1898",
    "object_bottle_gradient": "6a0fd631dd326581",
    "object_bottle_noise": "d5190416f593764f",
    "object_ball_none": "cc6f0a481e4faa5b",
    "object_ball_checker": "26199baf39f739d6",
    "object_ball_gradient": "11b8c78b44a2a668",
    "object_ball_noise": "973aa80b4722f0d1",
    "object_can_none": "cfa1749d70a6d30c",
    "object_can_checker": "c24745bbdc00c545",
    "object_can_gradient": "f70ba6afaba25ec9",
    "object_can_noise": "e18fb715397c2b73",
}

CUBE = O.ObjectSpec("cube", (0.05,), rgba=(0.8, 0.2, 0.1, 1.0), mass=0.12)
CUP = O.ObjectSpec("cup", (0.03, 0.04, 0.09), mass=0.2, texture="checker")
BOTTLE = O.ObjectSpec("bottle", (0.032, 0.2, 0.014, 0.04, 0.04), mass=0.4, texture="noise")
OBSTACLES = ((O.ObjectSpec("can", (0.03, 0.11)), (0.12, 0.0, 0.055), None),
             (O.ObjectSpec("bowl", (0.03, 0.065, 0.06), texture="gradient"), (-0.1, 0.05, 0.03), (0.9, 0, 0, 0.3)))
STATIC = [[0.1, 0.1, 0.05, 0.01, 0.02, 0.03], [-0.2, 0.0, 0.1, 0.05, 0.05, 0.05]]


def _scenes() -> dict:
    small, hand = S.small_config(48, 64), mjcf.hand_spec(paper_hand())
    rng = np.random.default_rng
    out = {f"scene_small_{i}": S.sample_scene(rng([7, i]), small) for i in range(4)}
    out.update({f"scene_full_{i}": S.sample_scene(rng([7, i])) for i in range(2)})
    out["scene_benchmark"] = S.sample_scene(rng([2029, 0]), S.world_config("default"))
    out.update({f"scene_randomized_{i}": S.sample_scene(rng([7, i]), S.randomized_config()) for i in range(3)})
    out["scene_hand_small"] = S.sample_scene(rng([7, 0]), small, hand_xml=hand)
    out["scene_hand_randomized"] = S.sample_scene(rng([7, 0]), S.randomized_config(), hand_xml=hand)
    out["scene_empty_hand"] = S.sample_scene(rng(11), small, hand_xml="<mujoco><worldbody/></mujoco>")
    return {k: S.scene_spec(v) for k, v in out.items()}


def _validation() -> dict:
    out = {}
    right = paper_hand()
    rest = lambda o: (0.0, 0.0, O.object_rest_z(o, sim.ValidationConfig().table_z))  # noqa: E731
    cases = {"cube": ((right, CUBE, rest(CUBE)), {}),
             "cup": ((right, CUP, rest(CUP)), {}),
             "bottle_obstacles": ((right, BOTTLE, (0.0, 0.0, 0.1), (0.98, 0.0, 0.1, 0.1),
                                   sim.ValidationConfig(max_contact_points=None, max_geom_pairs=None)),
                                  dict(obstacles=OBSTACLES, static_boxes=STATIC)),
             "bimanual": (((right, paper_hand("left")), CUBE, rest(CUBE)), {})}
    for name, (args, kw) in cases.items():
        for engine in ("mjx", "c"):
            out[f"validation_{name}_{engine}"] = sim.validation_spec(*args, engine=engine, **kw)
    return out


def _hands() -> dict:
    return {"hand_right": mjcf.hand_spec(paper_hand()),
            "hand_left_prefixed_no_self": mjcf.hand_spec(paper_hand("left"), prefix="l_", self_collision=False,
                                                         timestep=0.005),
            "hand_mounted": mjcf.mounted_hand_spec(paper_hand()),
            "hand_mounted_left_prefixed": mjcf.mounted_hand_spec(paper_hand("left"), prefix="left_")}


def _objects() -> dict:
    rng = np.random.default_rng(5)
    out = {}
    for kind in O.CLASSES:
        for t, tex in enumerate(O.TEXTURES):
            spec = O.sample_object(kind, rng, texture_p=tuple(float(j == t) for j in range(len(O.TEXTURES))))
            out[f"object_{kind}_{tex}"] = O.object_spec(spec, f"object_{kind}_{tex}")
    return out


@pytest.fixture(scope="module")
def specs() -> dict:
    out = {**_scenes(), **_validation(), **_hands(), **_objects()}
    assert set(out) == set(PINS)
    return out


def test_builders_compile_the_recorded_models(specs):
    """Bit for bit: every numeric field, name and render setting of each compiled model is the recorded one."""
    got = {name: fingerprint(spec.compile()) for name, spec in specs.items()}
    assert {k: v for k, v in got.items() if v != PINS[k]} == {}


# How MuJoCo triangulates a convex hull: its hull prisms have many coplanar vertices, and the 6-digit text moves
# them by up to 5e-7 relative, enough for qhull to split the same flat faces into other triangles and polygons
# (the same counts of vertices and faces, the same volume and inertia); the bounding-volume tree follows them.
HULL_TOPOLOGY = ("mesh_face", "mesh_facenormal", "mesh_normal", "mesh_graph", "mesh_extrema", "mesh_polymap",
                 "mesh_polynormal", "mesh_polyvert", "mesh_polyvertadr", "mesh_polyvertnum", "bvh_aabb",
                 "bvh_nodeid")


def test_the_spec_agrees_with_its_own_mjcf_text(specs):
    """The model compiled from ``spec.to_xml()`` has the same sizes, names and integer fields (types, ids,
    addresses, bitmasks) as the spec's own, its real fields agree to the 6 digits the text holds, its texels to
    one level of 255 (a colour rounded to 6 digits may round to the next byte); hull triangulations aside
    (HULL_TOPOLOGY)."""
    for name, spec in specs.items():
        a = fields(spec.compile())
        b = fields(mujoco.MjModel.from_xml_string(spec.to_xml()))
        assert sorted(a) == sorted(b), name
        for f in a:
            x, y = a[f], b[f]
            assert x.shape == y.shape, (name, f)
            if f in HULL_TOPOLOGY:
                continue
            if f == "tex_data":
                assert np.abs(x.astype(int) - y.astype(int)).max(initial=0) <= 1, name
            elif np.issubdtype(x.dtype, np.floating):
                # Derived quantities (inertias from meshes, the stat's means, invweight, acc0) move with the
                # rounded inputs; 6 digits of a size near 1 m are 1e-6 m.
                np.testing.assert_allclose(y, x, rtol=2e-4, atol=2e-5, err_msg=f"{name}: {f}")
            else:
                np.testing.assert_array_equal(y, x, err_msg=f"{name}: {f}")
