"""The seed's Figure 1 system as one call, :func:`run`: RGB-D frame in, a validated grasp of the detected object
out, as a chain of the stages of :mod:`jaxhand.pipeline.stages`.

Stages (each timed under these names; ``PipelineResult.timings`` in seconds):
  detect     ``jaxdet.Detector.detect`` on the RGB image (boxes in frame pixels, classes, scores);
  localize   per detection, its 3D position, yaw and size from the depth image (:mod:`jaxhand.perception.localize`);
  plan       grasp candidates around the target (top and side approaches, pinch and power pre-shapes), with
             pre-shape and closing joint targets from one batched IK call (:func:`jaxhand.planning.grasp.plan_grasps`);
  validate   every IK-feasible candidate simulated at once on K object hypotheses (candidates x hypotheses in
             one batch: :class:`jaxhand.sim.RobustValidator`), on MJX (``jit(vmap(scan(mjx.step)))``) or
             MuJoCo's C engine (``mujoco.rollout``): the perceived object and objects of the same class
             consistent with the perception (:func:`jaxhand.perception.localize.hypotheses`); the grasp that held on
             the most hypotheses, then with the largest worst-case margin to the success bounds over them,
             is chosen (:func:`jaxhand.pipeline.selection.margin_choice`);
  refine     the few best of them validated again on more, fresh hypotheses, and the choice made over all
             (``PipelineConfig.refine``; on by default on MuJoCo C);
  execute    the best validated grasp run again on the object as the simulator really has it (ground truth,
             when known: localization and size errors then show) or on the perceived object, with frames
             rendered for the report.

Compiles: the detector once per image shape bucket, the IK once per candidate count, MJX once per object
model (a new object spec is a new MuJoCo model). On a CPU, ``physics="c"`` avoids the MJX compile.

Bad input never crashes or returns NaN silently: shape, dtype and depth mismatches, a ``T_world_cam`` that is not
a rigid transform, depth not in metres and a ``table_z`` not below the camera raise ``ValueError`` at the entry
(:mod:`jaxhand.pipeline.checks`); a perceived scene that cannot be what the camera saw (the support plane not below
the camera; the target behind it, far outside the image or off the table) ends with status "impossible_geometry",
never a success; "nothing detected", "target class absent", "object out of reach" (beyond both arms' reach from their
homes), "no IK solution" (within reach, but no grasp candidate's fingertip targets are reachable by the hand) and
"no candidate held the object" come back as ``PipelineResult.status`` with a message.

Hands (``PipelineConfig.side``): "auto" (default) plans, validates and chooses with the right hand, and when
the target is beyond its reach or none of its candidates is IK-feasible or held in the validation, does the same
with the left hand (the right hand's mirror image, homed across the robot's midline), and, for a cube within both
hands' reach that neither holds alone, with both hands at once (the seed's Figure 9 b: a two-palm clamp,
:mod:`jaxhand.planning.bimanual`, validated with both hands in one model); "both" plans only those. The chosen grasp names
its hand (``grasp["hand"]``: "right", "left" or "both"; a two-hand grasp's wrist poses and joint targets are
``[right, left]`` pairs) and every candidate record carries ``"hand"``.

Target choice: :mod:`jaxhand.perception.targets`.

Neighbours: the other localized objects are obstacles in the validation model (a grasp that runs into one
fails there), one per physical object, each modelled with its best-scoring label whose geometry fits (the
same check as the target's) and grown by ``obstacle_margin`` (4 mm: a collision padding for their measured
size and position), and what the depth shows around the target that no perceived object explains
becomes static boxes that stop the hand (:mod:`jaxhand.perception.occupancy`: a neighbour missed, mislabelled or misplaced
by perception; the object does not collide with them, since a fixed box would hold up what leans on it);
the execution stage runs on the true scene objects when ``ground_truth`` gives them. Every verdict also says
what the grasp did to the neighbours (``neighbour_shift``, ``neighbour_tilt``: reported, not part of success),
and the choice prefers grasps that leave them standing (``PipelineConfig.spare_neighbours``, on by default).
"""
from __future__ import annotations

from typing import Callable, Optional

from jaxhand.pipeline import checks as _checks
from jaxhand.pipeline import stages as st
from jaxhand.pipeline.config import STATUS_NO_GRASP, STATUS_NO_IK, STATUS_OK, PipelineConfig, default_config, resolve
from jaxhand.pipeline.result import PipelineResult
from jaxhand.pipeline.scene_model import model_scene
from jaxhand.world import camera as cam

__all__ = ["run"]


def run(rgb, depth, intr: cam.Intrinsics, T_world_cam, detector=None, config: PipelineConfig | None = None, *,
        detections: Optional[dict] = None, table_z: Optional[float] = None, ground_truth=None,
        progress: Optional[Callable[[str], None]] = None) -> PipelineResult:
    """Runs the pipeline on one RGB-D frame (module docstring).

    Args:
      rgb, depth, intr, T_world_cam: the frame (see :func:`jaxhand.pipeline.stages.check_frame`).
      detector: a ``jaxdet.Detector`` whose class names are object classes; or None with ``detections``.
      config: :class:`jaxhand.pipeline.config.PipelineConfig`.
      detections: precomputed detections (dict with ``boxes [n, 4]``, ``scores [n]``, ``class_names [n]``),
        e.g. from another detector; used instead of ``detector``.
      table_z: the table height (metres, world z; below the camera); estimated from the depth when None.
      ground_truth: optional callable ``(LocalizedObject) -> (ObjectSpec, pos [3], yaw[, others]) | None``
        giving the simulator's true object for the execution stage, and optionally ``others``, a list of
        ``(ObjectSpec, pos [3], yaw)`` of the other objects on the table (obstacles during the execution);
        None executes on the perceived object among the perceived obstacles.
      progress: optional callable receiving each stage name as it starts.

    Returns: :class:`jaxhand.pipeline.result.PipelineResult`.

    Raises: TypeError / ValueError for bad frames or arguments (see :func:`jaxhand.pipeline.stages.check_frame`:
      among them a ``T_world_cam`` that is not rigid and depth not in metres; a ``table_z`` not below the camera).
    """
    cfg = default_config() if config is None else config
    rgb, depth, T = st.check_frame(rgb, depth, intr, T_world_cam)
    table_z = None if table_z is None else _checks.check_table_z(table_z, T)
    frame = st.Frame(rgb, depth, intr, T)
    if detector is None and detections is None:
        raise ValueError("pass a detector or precomputed detections")
    clock = st.Clock(progress)
    raw = clock.stage("detect", detector.detect, frame.rgb) if detections is None else detections
    dets = st.detection_records(raw, cfg.score_threshold)
    result = PipelineResult(status=STATUS_OK, message="", detections=dets.records, timings=clock.timings)
    try:
        st.require_listed(dets, cfg)
        seen = clock.stage("localize", st.perceive, frame, dets, cfg, table_z)
        st.require_target(seen, dets, cfg)
        result.target = seen.target
        st.require_possible(seen, frame)
        sides = st.reachable_sides(seen.target_object, cfg)
    except st.StageFailure as f:
        result.status, result.message = f.status, f.message
        return result
    s = resolve(cfg, seen.table_z)
    scene = model_scene(frame.depth, frame.intr, frame.T, seen, s)
    result.occupancy = scene.static.tolist()
    failures = []
    for side in sides:
        a = st.attempt(side, len(result.candidates), scene, s, clock)
        result.candidates.extend(a.records)
        if a.status == STATUS_OK:
            break
        failures.append((a.status, a.message))
    else:
        # the furthest any hand got decides the status (a grasp validated and failed beats no IK solution)
        result.status = STATUS_NO_GRASP if any(f[0] == STATUS_NO_GRASP for f in failures) else STATUS_NO_IK
        result.message = "; ".join(m for _, m in failures)
        return result
    result.grasp = a.grasp
    truth = ground_truth(scene.target) if ground_truth is not None else None
    ex = clock.stage("execute", st.execute, a, scene, s, truth)
    result.execution, result.frames = ex["record"], ex["frames"]
    return result
