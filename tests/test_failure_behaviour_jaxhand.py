"""Issue 35, the robot's rows: each case of its table that concerns jaxhand, reproduced as a user meets it (the
``jaxhand grasp`` command on files, ``pipeline.run`` as every other caller, ``ik.solve``), now refused with a
precise error or ended with a status that is never a success.

  singular T_world_cam (rotation block all zeros)   -> ValueError "rigid transform" (CLI exit 2, no report)
  depth in millimetres / an all-zero pose or depth   -> ValueError "millimetres?" / "all zeros" / "no valid reading"
  a scene whose geometry is impossible               -> ValueError at the entry or status "impossible_geometry"
  ik.solve(..., wrist_target=nan / inf)              -> ValueError; under jit the row fails, finite rest pose

No detector is loaded and nothing is planned or simulated: every case is decided before that (a few seconds).
"""
import dataclasses
import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from jaxhand import pipeline  # noqa: E402
from jaxhand.app import cli, demo  # noqa: E402
from jaxhand.pipeline import checks, stages  # noqa: E402
from jaxhand.pipeline.result import PipelineResult  # noqa: E402
from jaxhand.world import scene as sc  # noqa: E402


@pytest.fixture(scope="module")
def frame():
    """The default scene (cube, cup, bowl, bottle; camera 0.5 m above the 0.75 m table) rendered, with its
    objects' true visible boxes as detections."""
    s = demo.default_scene()
    f = sc.render(s)
    boxes, _ = sc.visible_boxes(f.segmentation, len(s.objects))
    dets = {"boxes": boxes, "scores": np.linspace(0.99, 0.9, len(boxes)).astype(np.float32),
            "class_names": [o.spec.kind for o in s.objects]}
    return f, dets


def _singular(T):
    T = np.array(T, np.float64)
    T[:3, :3] = 0.0
    return T


def _cfg():
    return pipeline.default_config(physics="c", frame_size=(60, 80), max_candidates=8, frames=0, refine=0)


def _files(tmp_path, f, *, T=None, depth=None, table_z=0.75, depth_name="depth.npy"):
    """A user's frame on disk as ``jaxhand grasp`` reads it: rgb.png, the depth (.npy float metres, or a 16-bit
    PNG in millimetres when ``depth_name`` ends in .png) and camera.json (intrinsics, T_world_cam, table_z)."""
    import cv2

    rgb, d = tmp_path / "rgb.png", tmp_path / depth_name
    cv2.imwrite(str(rgb), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
    depth = f.depth if depth is None else depth
    if depth_name.endswith(".png"):
        cv2.imwrite(str(d), np.asarray(depth, np.uint16))
    else:
        np.save(d, depth)
    i = f.intrinsics
    meta = {"intrinsics": {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy, "height": i.height, "width": i.width},
            "T_world_cam": np.asarray(f.T_world_cam if T is None else T).tolist()}
    if table_z is not None:
        meta["table_z"] = table_z
    camera = tmp_path / "camera.json"
    camera.write_text(json.dumps(meta))
    return str(rgb), str(d), str(camera)


def _grasp_cli(tmp_path, files, capsys):
    out = tmp_path / "out"
    code = cli.main(["grasp", "--rgb", files[0], "--depth", files[1], "--camera", files[2], "--out", str(out),
                     "--physics", "c", "--candidates", "8", "--frames", "0", "--quiet"])
    err = capsys.readouterr().err
    assert not (out / "report.json").exists(), "a refused frame must not leave a report behind"
    return code, err


# --- row: singular T_world_cam -------------------------------------------------------------------------------


def test_grasp_cli_refuses_a_singular_camera_pose(frame, tmp_path, capsys):
    """The issue's case: ``jaxhand grasp`` with the rotation block of T_world_cam all zeros (and table_z given)
    reported status ok and success: true, every object at the camera's x, y. Now exit 2 and a clear error,
    before the detector loads."""
    f, _ = frame
    code, err = _grasp_cli(tmp_path, _files(tmp_path, f, T=_singular(f.T_world_cam)), capsys)
    assert code == 2
    assert "rigid transform" in err and "rotation block is all zeros" in err and "camera.json" in err


@pytest.mark.parametrize("table_z", [0.75, None])
def test_pipeline_run_refuses_a_singular_camera_pose(frame, table_z):
    """Every caller of ``pipeline.run`` passes the same check (not only the CLI)."""
    f, dets = frame
    with pytest.raises(ValueError, match="rigid transform.*rotation block is all zeros"):
        pipeline.run(f.rgb, f.depth, f.intrinsics, _singular(f.T_world_cam), config=_cfg(), detections=dets,
                     table_z=table_z)


def _rot(axis, angle):
    import scipy.spatial.transform as tf

    return tf.Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * angle).as_matrix()


@pytest.mark.parametrize("bad, match", [
    ("scaled", "not orthonormal"), ("sheared", "not orthonormal"), ("rank_one", "not orthonormal"),
    ("reflection", r"det R = -1.*reflection"), ("last_row", r"last row"), ("nan", "finite"), ("shape", "finite")])
def test_non_rigid_poses_are_refused_with_what_is_wrong(frame, bad, match):
    f, _ = frame
    T = np.array(f.T_world_cam, np.float64)
    if bad == "scaled":
        T[:3, :3] *= 1.01
    elif bad == "sheared":
        T[:3, :3] = T[:3, :3] @ np.array([[1, 0.05, 0], [0, 1, 0], [0, 0, 1.0]])
    elif bad == "rank_one":
        T[:3, :3] = np.outer([1.0, 0, 0], [1.0, 0, 0])
    elif bad == "reflection":
        T[:3, 0] *= -1                                   # x left: a left-handed camera frame
    elif bad == "last_row":
        T[3] = [0, 0, 1.0, 1.0]
    elif bad == "nan":
        T[0, 3] = np.nan
    elif bad == "shape":
        T = T[:3]
    with pytest.raises(ValueError, match=match):
        checks.check_pose(T)
    with pytest.raises(ValueError, match="T_world_cam"):
        stages.check_frame(f.rgb, f.depth, f.intrinsics, T)


def test_rigid_poses_within_the_tolerance_pass(frame):
    """Any rotation and translation passes, also as float32 or written with 4 decimals (error ~1e-4 < POSE_TOL);
    returned float64 and unchanged."""
    f, _ = frame
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = np.eye(4)
        T[:3, :3] = _rot(rng.normal(size=3), rng.uniform(0, np.pi))
        T[:3, 3] = rng.uniform(-3, 3, 3)
        for Tk in (T, T.astype(np.float32), np.round(T, 4)):
            out = checks.check_pose(Tk)
            assert out.dtype == np.float64 and np.array_equal(out, np.asarray(Tk, np.float64))
    T = np.array(f.T_world_cam)
    T[:3, :3] *= 1 + 2 * checks.POSE_TOL                 # just beyond the tolerance
    with pytest.raises(ValueError, match="orthonormal"):
        checks.check_pose(T)


# --- row: depth in millimetres, an all-zero pose or depth ----------------------------------------------------


def test_depth_in_millimetres_is_named(frame, tmp_path, capsys):
    """Depth in millimetres in a float .npy (where metres are expected) said "target class None not among the
    localized detections" after minutes of localization; now "millimetres?" at the entry, from the CLI and
    from ``pipeline.run``."""
    f, dets = frame
    code, err = _grasp_cli(tmp_path, _files(tmp_path, f, depth=f.depth * 1000.0), capsys)
    assert code == 2 and "millimetres? depth must be in metres" in err and "target class" not in err
    with pytest.raises(ValueError, match=r"median valid depth is \d+ m, over 20 m: millimetres\?"):
        pipeline.run(f.rgb, f.depth * 1000.0, f.intrinsics, f.T_world_cam, config=_cfg(), detections=dets)


def test_depth_units_threshold_is_the_median_of_valid_readings():
    """Invalid readings (0, NaN, inf) do not count; a median of 20 m passes, above it fails; a few far readings
    (a window, the floor through a gap) do not trip it."""
    d = np.zeros((10, 10), np.float32)
    d[:5] = 20.0
    d[5, :3] = np.nan
    checks.check_depth_units(d)                          # median of the valid readings: exactly 20 m
    with pytest.raises(ValueError, match="millimetres"):
        checks.check_depth_units(np.where(d > 0, 20.5, d))
    near = np.full((10, 10), 1.2, np.float32)
    near[:4] = 5000.0                                    # 40 % of the readings far away
    checks.check_depth_units(near)


def test_all_zero_pose_is_named(frame, tmp_path, capsys):
    f, dets = frame
    code, err = _grasp_cli(tmp_path, _files(tmp_path, f, T=np.zeros((4, 4)), table_z=None), capsys)
    assert code == 2 and "T_world_cam is all zeros" in err and "target class" not in err
    with pytest.raises(ValueError, match="T_world_cam is all zeros"):
        pipeline.run(f.rgb, f.depth, f.intrinsics, np.zeros((4, 4)), config=_cfg(), detections=dets)


@pytest.mark.parametrize("depth_name", ["depth.npy", "depth.png"])
def test_all_zero_depth_is_named(frame, tmp_path, capsys, depth_name):
    """An all-zero depth, as float metres (.npy) or a 16-bit PNG in millimetres."""
    f, _ = frame
    files = _files(tmp_path, f, depth=np.zeros_like(f.depth), depth_name=depth_name)
    code, err = _grasp_cli(tmp_path, files, capsys)
    assert code == 2 and "depth has no valid reading (all zero or non-finite)" in err and "target class" not in err


# --- row: a scene whose geometry is impossible never reports success -----------------------------------------


def test_camera_looking_up_is_impossible_geometry_not_target_absent(frame):
    """A rigid pose whose camera axes are flipped (OpenGL's y up, z backwards, where OpenCV's are expected)
    passes the pose check, but puts the table above the camera: status "impossible_geometry" naming the
    support plane and the axes, never a success (it used to say "target class None not among the localized
    detections")."""
    f, dets = frame
    T = f.T_world_cam @ np.diag([1.0, -1.0, -1.0, 1.0])
    checks.check_pose(T)
    r = pipeline.run(f.rgb, f.depth, f.intrinsics, T, config=pipeline.default_config(target=None, physics="c"),
                     detections=dets)
    assert r.status == pipeline.STATUS_IMPOSSIBLE and not r.success
    assert "support plane" in r.message and "not below the camera" in r.message and "OpenCV" in r.message
    assert r.grasp is None and r.execution is None and not r.candidates
    assert json.loads(json.dumps(r.to_dict()))["success"] is False


@pytest.mark.parametrize("table_z, match", [(1.30, "not below the camera"), (1250.0, "not below the camera"),
                                            (float("nan"), "finite"), ("high", "number of metres")])
def test_table_above_the_camera_or_not_a_number_is_refused(frame, tmp_path, capsys, table_z, match):
    """A given table height at or above the camera (1250: millimetres) cannot be seen from it."""
    f, dets = frame
    with pytest.raises(ValueError, match=match):
        pipeline.run(f.rgb, f.depth, f.intrinsics, f.T_world_cam, config=_cfg(), detections=dets, table_z=table_z)
    if isinstance(table_z, float) and np.isfinite(table_z):
        code, err = _grasp_cli(tmp_path, _files(tmp_path, f, table_z=table_z), capsys)
        assert code == 2 and match in err


def _perceived_cube(frame):
    f, dets = frame
    rgb, depth, T = stages.check_frame(f.rgb, f.depth, f.intrinsics, f.T_world_cam)
    fr = stages.Frame(rgb, depth, f.intrinsics, T)
    seen = stages.perceive(fr, stages.detection_records(dets, 0.3), pipeline.default_config(target="cube"), None)
    return fr, seen


def test_target_that_the_camera_cannot_have_seen_is_impossible(frame):
    """The perceived target is checked against the view before planning: in front of the camera, near the
    image, resting on the table. The real perception of the default scene passes; moved behind the camera,
    far outside the picture, floating or sunk, or NaN, it is impossible (``require_possible`` raises the
    status that ends the run)."""
    fr, seen = _perceived_cube(frame)
    lo = seen.target_object
    assert checks.target_problem(lo, seen.table_z, fr.intr, fr.T) is None
    stages.require_possible(seen, fr)
    moved = {"behind the camera": fr.T[:3, 3] - 0.3 * fr.T[:3, 2],           # 30 cm back along the optical axis
             "far outside": lo.position + np.array([3.0, 0.0, 0.0]),
             "above its rest": lo.position + np.array([0.0, 0.0, 0.1]),
             "below its rest": lo.position - np.array([0.0, 0.0, 0.05]),
             "not finite": np.array([np.nan, 0.0, 0.8])}
    for what, p in moved.items():
        bad = dataclasses.replace(lo, position=p)
        msg = checks.target_problem(bad, seen.table_z, fr.intr, fr.T)
        assert msg is not None and what in msg, (what, msg)
        located = dict(seen.located)
        located[seen.target] = bad
        with pytest.raises(stages.StageFailure) as e:
            stages.require_possible(dataclasses.replace(seen, located=located), fr)
        assert e.value.status == pipeline.STATUS_IMPOSSIBLE


def test_success_needs_status_ok_and_a_held_execution():
    """How success is decided: status "ok" and the executed grasp's simulator verdict. A run ended with any
    other status, "impossible_geometry" among them, is never a success, whatever an execution record says."""
    held = {"success": True}
    assert PipelineResult(status="ok", message="", detections=[], execution=held).success
    for status in ("impossible_geometry", "target_absent", "nothing_detected", "out_of_reach", "no_ik_solution",
                   "no_valid_grasp"):
        r = PipelineResult(status=status, message="why", detections=[], execution=held)
        assert not r.success and r.to_dict()["success"] is False
    assert not PipelineResult(status="ok", message="", detections=[], execution={"success": False}).success
    assert not PipelineResult(status="ok", message="", detections=[]).success


# --- row: ik.solve with a non-finite wrist target ------------------------------------------------------------


@pytest.fixture(scope="module")
def hand_tips():
    import jax.numpy as jnp

    from jaxhand.kinematics.hand import paper_hand

    hand = paper_hand()
    return hand, hand.fk(jnp.full((2, 21), 0.2, jnp.float32)).fingertips


@pytest.mark.parametrize("wrist, where", [(np.nan, r"\(nan\)"), (np.inf, r"\(inf\)"), (-np.inf, r"\(-inf\)"),
                                          (np.array([0.1, np.nan], np.float32), r"\(nan at row\(s\) \[1\]\)"),
                                          ("jax", r"\(inf at row\(s\) \[0\]\)")])
def test_ik_rejects_non_finite_wrist_targets(hand_tips, wrist, where):
    """``ik.solve(..., wrist_target=nan)`` gave NaN joint angles; now a ValueError naming the value and rows
    (NumPy, Python and concrete JAX values alike)."""
    import jax
    import jax.numpy as jnp

    from jaxhand.kinematics import ik

    hand, tips = hand_tips
    if isinstance(wrist, str):
        wrist = jnp.array([jnp.inf, 0.0])
    with pytest.raises(ValueError, match=r"wrist_target contains NaN or inf " + where + ".*finite radians"):
        ik.solve(hand, tips, jax.random.key(0), wrist_target=wrist)


def test_ik_under_jit_fails_the_non_finite_row_with_a_finite_rest_pose(hand_tips):
    """Under ``jit`` the value cannot be checked: the row with a NaN wrist comes back ``success=False``,
    ``error=inf`` and the (clipped) rest pose, finite; the other row is solved as without jit."""
    import jax
    import jax.numpy as jnp

    from jaxhand.kinematics import ik

    hand, tips = hand_tips
    kw = dict(num_seeds=1, max_iters=2)
    r = jax.jit(lambda t, w: ik.solve(hand, t, jax.random.key(0), wrist_target=w, **kw))(tips, jnp.array([0.2, jnp.nan]))
    q = np.asarray(r.q)
    assert np.all(np.isfinite(q))
    assert not bool(r.success[1]) and np.isinf(float(r.error[1]))
    np.testing.assert_array_equal(q[1], np.clip(np.zeros(21), np.asarray(hand.lower), np.asarray(hand.upper)))
    ref = ik.solve(hand, tips[:1], jax.random.key(0), wrist_target=0.2, **kw)
    assert np.isfinite(float(r.error[0])) and abs(float(r.error[0]) - float(ref.error[0])) < 1e-5


def test_unknown_or_missing_validation_engine_is_refused(monkeypatch):
    """An engine name outside ``jaxhand.sim.ENGINES`` names the choices; ``physics="warp"`` without NVIDIA Warp
    says what to install, at configuration time rather than at the first validation minutes later."""
    import importlib.util

    with pytest.raises(ValueError, match="'mjx', 'c', 'warp', got 'cuda'"):
        pipeline.default_config(physics="cuda")
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "warp" else real(name, *a))
    with pytest.raises(ValueError, match=r"pip install -e '\.\[warp\]'"):
        pipeline.default_config(physics="warp")
