"""The main job: ``python -m jaxhand demo`` (the embedded default scene) and ``python -m jaxhand grasp`` (a
user's own RGB-D frame), both through :func:`jaxhand.pipeline.run` with the shipped detector.

The default scene is the paper's Figure 9 setting: a cube, a cup, a bowl and a bottle on a table in front of
the robot, seen by its head-mounted Kinect-like camera; the target is the cube. The scene is rendered by
MuJoCo, so the simulator's ground truth measures the localization error, and the chosen grasp is executed on
the true object (its true size, pose and mass), not on the perceived one.
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Optional

import numpy as np

from jaxhand.world import camera as cam
from jaxhand.world import objects as obj

__all__ = ["DEFAULT_DETECTOR", "default_scene", "run_demo", "run_on_files", "load_frame"]

DEFAULT_DETECTOR = Path(__file__).resolve().parents[1] / "assets" / "tabletop_detector"
"""The shipped detector (trained by experiments/detector/train_tabletop_detector.sh; see its README.md)."""


def default_scene(height: int = 424, width: int = 512):
    """The embedded default scene (deterministic): cube, cup, bowl, bottle on a 0.75 m table, camera 0.5 m
    above and 0.55 m in front of the table centre looking at it. Returns a :class:`jaxhand.world.scene.Scene`."""
    from jaxhand.world import scene as sc

    cfg = sc.SceneConfig(camera=sc.CameraConfig(height=height, width=width))
    table = cfg.table_height
    specs = [
        ("cube", obj.ObjectSpec("cube", (0.05,), rgba=(0.85, 0.15, 0.12, 1), mass=0.12), (0.02, 0.02), 0.3),
        ("cup", obj.ObjectSpec("cup", (0.032, 0.04, 0.09), rgba=(0.95, 0.95, 0.92, 1), mass=0.2,
                               texture="checker", rgba2=(0.2, 0.3, 0.6, 1)), (-0.17, 0.06), 2.2),
        ("bowl", obj.ObjectSpec("bowl", (0.034, 0.068, 0.06), rgba=(0.25, 0.55, 0.65, 1), mass=0.25),
         (0.18, 0.08), 0.0),
        ("bottle", obj.ObjectSpec("bottle", (0.032, 0.2, 0.014, 0.04, 0.04), rgba=(0.3, 0.6, 0.35, 1), mass=0.4),
         (0.09, -0.09), 0.0),
    ]
    placed = [sc.PlacedObject(name=f"obj{i}", spec=s, pos=(x, y, obj.object_rest_z(s, table)), yaw=yaw)
              for i, (_, s, (x, y), yaw) in enumerate(specs)]
    T = cam.look_at(eye=(0.0, -0.55, table + 0.5), target=(0.0, 0.0, table))
    return sc.make_scene(placed, T, cfg)


def load_frame(rgb_path, depth_path, camera_path):
    """Reads a user's RGB-D frame.

    Args:
      rgb_path: PNG/JPEG colour image. depth_path: ``.npy`` float metres, or a 16-bit PNG in millimetres.
      camera_path: JSON with ``intrinsics`` {fx, fy, cx, cy, height, width}, ``T_world_cam`` [4][4] (OpenCV
        axes, world z up) and optionally ``table_z`` (metres) — the format ``render-dataset`` writes.

    Returns: (rgb uint8 [H, W, 3], depth float32 [H, W] metres, Intrinsics, T_world_cam [4, 4], table_z | None).

    Raises: ValueError naming a missing or unreadable file, or a camera JSON without the needed keys.
    """
    import cv2

    for p in (rgb_path, depth_path, camera_path):
        if not os.path.isfile(p):
            raise ValueError(f"file not found: {p}")
    bgr = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot read image {rgb_path}")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if str(depth_path).endswith(".npy"):
        try:
            depth = np.load(depth_path)
        except (ValueError, OSError) as e:
            raise ValueError(f"cannot read depth {depth_path}: {e}") from None
        if not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(f"depth {depth_path} must hold float metres, got dtype {depth.dtype}")
        depth = depth.astype(np.float32)
    else:
        raw = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
            raise ValueError(f"depth {depth_path} must be a .npy in metres or a single-channel 16-bit PNG in mm")
        depth = raw.astype(np.float32) / 1000.0
    try:
        meta = json.loads(Path(camera_path).read_text())
        intr = cam.Intrinsics.from_dict(meta["intrinsics"])
        T = np.asarray(meta["T_world_cam"], np.float64)
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"camera file {camera_path}: needs 'intrinsics' and 'T_world_cam' ({e!r})") from None
    return rgb, depth, intr, T, meta.get("table_z")


def _detector(checkpoint):
    from jaxdet import Detector

    path = Path(checkpoint) if checkpoint else DEFAULT_DETECTOR
    if not path.exists():
        raise ValueError(f"detector checkpoint not found: {path}")
    return Detector.load(str(path))


def _progress(quiet: bool):
    if quiet:
        return None
    t0 = time.perf_counter()

    def say(stage):
        print(f"[{time.perf_counter() - t0:7.1f} s] {stage} ...", flush=True)
    return say


def run_demo(out_dir="out", *, checkpoint=None, config=None, quiet: bool = False, sensor: str = "ideal") -> dict:
    """Renders the default scene, passes the frame through the ``sensor`` model (a preset name of
    :mod:`jaxhand.world.sensor`, seeded by ``frame_seed(0, 0)``; "ideal" by default), runs the pipeline with the
    shipped detector, executes the chosen grasp on the true object and writes ``detections.png``, ``grasp.png``,
    ``scene.png``, ``report.json`` (its ``sensor`` names the sensor) and ``report.md`` to ``out_dir``. Returns
    the JSON report as a dict. Raises ValueError on an unknown sensor."""
    import cv2

    from jaxhand import pipeline
    from jaxhand.app import report
    from jaxhand.world import scene as sc
    from jaxhand.world import sensor as sensor_model

    sensor_model.preset(sensor)
    cfg = pipeline.default_config(target="cube") if config is None else config
    say = _progress(quiet)
    t0 = time.perf_counter()
    if say:
        say("render")
    scene = default_scene()
    frame = sensor_model.apply(sc.render(scene), sensor, sensor_model.frame_seed(0, 0))
    t_render = time.perf_counter() - t0
    if say:
        say("load detector")
    det = _detector(checkpoint)
    objs = scene.objects

    def nearest(kind, position):
        same = [o for o in objs if o.spec.kind == kind]
        if not same:
            return None
        o = min(same, key=lambda o: np.linalg.norm(np.asarray(o.pos) - position))
        return o.spec, np.asarray(o.pos, np.float64), float(o.yaw)

    def truth(lo):
        return nearest(lo.kind, lo.position)

    res = pipeline.run(frame.rgb, frame.depth, frame.intrinsics, frame.T_world_cam, det, cfg,
                       table_z=None, ground_truth=truth, progress=say)
    res.timings = {"render": round(t_render, 4), **res.timings}
    gt = []
    for o in objs:
        gt.append({"kind": o.spec.kind, "position": [float(v) for v in o.pos], "yaw": float(o.yaw),
                   "size": dict(o.spec.params)})
    for d in res.detections:
        if "position" in d:
            t = nearest(d["class_name"], np.asarray(d["position"]))
            if t is not None:
                d["localization_error_mm"] = float(1000 * np.linalg.norm(np.asarray(d["position"]) - t[1]))
    out = Path(out_dir)
    files = report.write_report(res, out, frame.rgb, extra={"ground_truth": gt, "scene": "default",
                                                                   "sensor": frame.sensor},
                                score_threshold=cfg.score_threshold)
    cv2.imwrite(str(out / "scene.png"), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
    if say:
        say(f"done: status {res.status}, executed grasp success {res.success}; wrote {', '.join(files)} to {out}")
    return json.loads((out / "report.json").read_text())


def run_on_files(rgb_path, depth_path, camera_path, out_dir="out", *, checkpoint=None, config=None,
                 quiet: bool = False) -> dict:
    """The pipeline on a user's RGB-D frame (see :func:`load_frame`); executes on the perceived object.

    Raises: ValueError for unreadable files and for a frame :func:`jaxhand.pipeline.run` refuses (a ``T_world_cam``
    that is not rigid, depth not in metres, a ``table_z`` not below the camera, ...), checked before the detector
    loads."""
    from jaxhand import pipeline
    from jaxhand.app import report

    rgb, depth, intr, T, table_z = load_frame(rgb_path, depth_path, camera_path)
    try:
        _, depth, T = pipeline.check_frame(rgb, depth, intr, T)       # fail before the detector loads
        if table_z is not None:
            table_z = pipeline.check_table_z(table_z, T)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{rgb_path}, {depth_path}, {camera_path}: {e}") from None
    cfg = pipeline.default_config() if config is None else config
    say = _progress(quiet)
    det = _detector(checkpoint)
    res = pipeline.run(rgb, depth, intr, T, det, cfg, table_z=table_z, progress=say)
    files = report.write_report(res, out_dir, rgb, score_threshold=cfg.score_threshold)
    if say:
        say(f"done: status {res.status} ({res.message or 'grasp executed'}); wrote {', '.join(files)}")
    return json.loads((Path(out_dir) / "report.json").read_text())
