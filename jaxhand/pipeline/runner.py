"""The seed's Figure 1 system as one call: RGB-D frame in, a validated grasp of the detected object out.

Stages (each timed; ``PipelineResult.timings`` in seconds):
  detect     ``jaxdet.Detector.detect`` on the RGB image (boxes in frame pixels, classes, scores);
  localize   per detection, its 3D position, yaw and size from the depth image (:mod:`jaxhand.perception.localize`);
  plan       grasp candidates around the target (top and side approaches, pinch and power pre-shapes), with
             pre-shape and closing joint targets from one batched IK call (:func:`jaxhand.planning.grasp.plan_grasps`);
  validate   every IK-feasible candidate simulated at once on K object hypotheses (candidates x hypotheses in
             one batch: :class:`jaxhand.sim.RobustValidator`), on MJX (``jit(vmap(scan(mjx.step)))``) or
             MuJoCo's C engine (``mujoco.rollout``): the perceived object and objects of the same class
             consistent with the perception (:func:`jaxhand.perception.localize.hypotheses`); the grasp that held on
             the most hypotheses, then with the largest worst-case margin to the success bounds over them,
             is chosen (:func:`margin_choice`);
  refine     the few best of them validated again on more, fresh hypotheses, and the choice made over all
             (``PipelineConfig.refine``; on by default on MuJoCo C);
  execute    the best validated grasp run again on the object as the simulator really has it (ground truth,
             when known: localization and size errors then show) or on the perceived object, with frames
             rendered for the report.

Compiles: the detector once per image shape bucket, the IK once per candidate count, MJX once per object
model (a new object spec is a new MuJoCo model). On a CPU, ``physics="c"`` avoids the MJX compile.

Bad input never crashes or returns NaN silently: shape, dtype and depth mismatches raise ``ValueError`` at the
entry; "nothing detected", "target class absent", "object out of reach" (beyond both arms' reach from their
homes), "no IK solution" (within reach, but no grasp candidate's fingertip targets are reachable by the hand) and
"no candidate held the object" come back as ``PipelineResult.status`` with a message.

Hands (``PipelineConfig.side``): "auto" (default) plans, validates and chooses with the right hand, and when
the target is beyond its reach or none of its candidates is IK-feasible or held in the validation, does the same
with the left hand (the right hand's mirror image, homed across the robot's midline), and, for a cube within both
hands' reach that neither holds alone, with both hands at once (the seed's Figure 9 b: a two-palm clamp,
:mod:`jaxhand.planning.bimanual`, validated with both hands in one model); "both" plans only those. The chosen grasp names
its hand (``grasp["hand"]``: "right", "left" or "both"; a two-hand grasp's wrist poses and joint targets are
``[right, left]`` pairs) and every candidate record carries ``"hand"``.

Target choice (:func:`choose_target`): among the detections of the target class, those whose measured height
and top width fit that class (:func:`jaxhand.perception.localize.plausible`) come first (the detector sometimes boxes a
ball as a cube), and among them one inside the class's own size ranges before one inside the widened ranges
only, then the best score; if none fits, a detection of another class that fits the target and not its own
label is taken, unless another box on the same object fits that box's own label (the object is then
explained as something else); failing that, a detection of the target class scoring between
``target_score_threshold`` and ``score_threshold`` that fits; failing that, one of another class in that score band that fits the target and
not its own label. A detection of the target class whose measured size contradicts the class is never taken
(the run reports the target absent, naming those detections).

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

import dataclasses
import math
import time
from typing import Any, Callable, Optional, Sequence

import jax
import numpy as np

from jaxhand.planning import bimanual as _bi
from jaxhand.perception import depth as _depth
from jaxhand.world import camera as cam
from jaxhand.planning import grasp as _grasp
from jaxhand.perception import localize as _loc
from jaxhand.world import objects as _obj
from jaxhand.perception import occupancy as _occ
from jaxhand import sim as _sim

__all__ = ["PipelineConfig", "default_config", "PipelineResult", "check_frame", "run", "execute_grasp",
           "grasp_candidates", "STATUS_OK", "STATUS_NOTHING", "STATUS_NO_TARGET", "STATUS_UNREACHABLE", "STATUS_NO_IK",
           "STATUS_NO_GRASP", "verdict_margins", "margin_choice", "spared"]

STATUS_OK = "ok"
STATUS_NOTHING = "nothing_detected"
STATUS_NO_TARGET = "target_absent"
STATUS_UNREACHABLE = "out_of_reach"
STATUS_NO_IK = "no_ik_solution"
STATUS_NO_GRASP = "no_valid_grasp"


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Pipeline settings.

    Attributes:
      target: class to grasp (one of :data:`jaxhand.world.objects.CLASSES`); None: the highest-scoring detection of a
        graspable class.
      score_threshold: detections below it are ignored (0.3: soft-NMS lowers the scores of overlapping boxes,
        and a target-driven search takes the best box of its class).
      target_score_threshold: when ``target`` is named and no detection at ``score_threshold`` is (or fits
        as) that class, its detections down to this score whose depth fits the class are taken, the best
        first (``low_score_target`` in their detection record): a score threshold decides what to list,
        while a named class's best box that the depth confirms is the answer to "where is the cup". On seed
        9001 scene 83 the cup's box scored 0.299 (and "can" 0.52 on the same cup). 1.0 turns it off.
      side: "right", "left", "both" or "auto" (default): which hand grasps. "auto" tries the right hand, then
        the left one when the target is beyond the right hand's reach or the right hand finds no IK-feasible or
        validated grasp (seed 8080 scene 82, seed 9191 scene 29: targets 0.61-0.63 m from the right hand's
        home, 0.27-0.31 m from the left's), then both hands at once for a cube within both hands' reach. The
        left hand plans as the right hand's mirror image (:func:`jaxhand.planning.grasp.plan_grasps`). "both": only
        two-hand clamps (:func:`jaxhand.planning.bimanual.plan_bimanual`; cubes only, else "no IK solution").
      physics: "mjx" or "c" (validation engine).
      max_candidates: at most this many candidates are validated in one batch (fixed batch: the MJX compile
        is reused across calls; the batch is padded by repeating candidates): the IK-feasible ones by IK
        error, then, if room is left, those within ``near_ik_error`` (the simulation is the judge; a
        fingertip that misses its planned contact may still hold with another part of the finger).
      near_ik_error: metres, see ``max_candidates``.
      obstacles: put the other localized objects into the validation model; None (default): on for
        ``physics="c"`` (its broad phase skips far pairs), off for MJX (which pays for every hand-obstacle pair
        of every candidate at every step, and compiles a bigger model).
      obstacle_jitter: metres (standard deviation); > 0 with ``physics="c"`` and ``hypotheses > 1``: every
        object hypothesis but the first (and every refine hypothesis) sees the neighbours shifted by a random
        horizontal offset of this spread, so a grasp must hold whatever their exact place (0 = off, the
        default: an A/B knob; seed 1212's executed failures held their object alone and failed among the true
        neighbours).
      spare_neighbours: prefer grasps that leave the neighbours standing: the choice ranks first by the
        hypotheses on which a candidate held the object AND no neighbour ended leaning more than
        ``neighbour_tilt`` (radians) or moved more than ``neighbour_shift`` (metres) on the table
        (:class:`jaxhand.sim.ValidationResult`'s neighbour measures, in the validation's perceived scene), then
        as without (a grasp that knocks a neighbour still beats none). On by default: on seed 2323's 100
        scenes the executed grasps knocked a neighbour over in 2 runs of 93 against 8 without, pushed one
        more than 2 cm in 5 against 14, and held 92 of 96 targets against 91 (no run lost;
        ``experiments/results/pipeline.md``). Every candidate record carries ``neighbours_spared``.
      obstacle_margin: metres the perceived neighbours grow by in the validation model
        (:func:`jaxhand.world.objects.inflated`), a collision padding for what perception gets wrong about them: a
        neighbour's rim measured 2 mm small turns a 5 mm gap the real fingers cannot pass into a 7 mm one the
        simulated fingers do (seed 8383 scenes 45 and 95: grasps that held every hypothesis among the perceived
        neighbours and failed among the true ones). The execution stage never sees the padding.
      occupancy: also put the depth readings around the target that no modelled object explains into the
        validation model, as static boxes (:func:`jaxhand.perception.occupancy.unexplained_boxes`: missed, mislabelled
        or misplaced neighbours); None (default): as ``obstacles``.
      reach: hand workspace (metres): the target's horizontal distance from the hand's home
        (``home_xy`` / ``left_home_xy``) must not exceed it, else the object is out of that hand's reach.
      home_xy, left_home_xy: the right / left hand mount's home position in the world xy (metres; the
        left is the right's mirror image across the robot's midline, y = 0).
      grasp: :class:`jaxhand.planning.grasp.GraspConfig` (its ``table_z`` is set from the frame).
      bimanual: :class:`jaxhand.planning.bimanual.BimanualConfig` of the two-hand clamps (``table_z`` set likewise).
      validation: :class:`jaxhand.sim.ValidationConfig` (its ``table_z`` is set from the frame).
      frames: number of execution frames rendered (0: none). frame_size: (H, W) of those renders.
      seed: PRNG seed of the IK seeds and of the object hypotheses.
      hypotheses: K, object hypotheses every candidate is validated on (:func:`jaxhand.perception.localize.hypotheses`:
        the perceived object, then the class's unseen parameters and the measured ones within the
        localization error; 1 = the perceived object only). The chosen grasp is the one that held on the
        most hypotheses (ties: the larger worst-case margin, then the smaller IK error; :func:`margin_choice`).
        MuJoCo C varies sizes too; MJX varies mass, friction and position on the perceived geometry (one
        compiled model). None: 6 on MuJoCo C, 1 on MJX (on a CPU the
        MJX batch of candidates x hypotheses would take the demo past its time budget; pass K to use it).
      max_rollouts: bound on candidates x hypotheses per validation call: at most
        ``max(1, max_rollouts // hypotheses)`` candidates (and ``max_candidates``) are validated. None: 256
        on MuJoCo C, 64 on MJX (a compiled batch; on a CPU its cost grows with every row, and the demo must
        stay within minutes).
      refine: M, the best candidates of the first validation that are validated again on
        ``refine_hypotheses`` fresh hypotheses; the grasp executed is then chosen by :func:`margin_choice` over
        all ``hypotheses + refine_hypotheses`` of them (the first validation's scores of its own winners are
        biased upward: a fragile grasp that held 6 of 6 by luck is caught by the second look). None: 8 on
        MuJoCo C with ``hypotheses > 1``, else 0 (off; on MJX it is a second compiled batch).
        refine_hypotheses: K2 of that second validation.
    """

    target: Optional[str] = None
    score_threshold: float = 0.3
    target_score_threshold: float = 0.1
    side: str = "auto"
    physics: str = "mjx"
    max_candidates: int = 32
    near_ik_error: float = 0.02
    obstacles: Optional[bool] = None
    obstacle_margin: float = 0.004
    obstacle_jitter: float = 0.0
    spare_neighbours: bool = True
    neighbour_tilt: float = 0.5
    neighbour_shift: float = 0.02
    occupancy: Optional[bool] = None
    reach: float = 0.6
    home_xy: tuple[float, float] = (0.0, -0.35)
    left_home_xy: tuple[float, float] = (0.0, 0.35)
    grasp: _grasp.GraspConfig = dataclasses.field(default_factory=_grasp.default_config)
    bimanual: _bi.BimanualConfig = dataclasses.field(default_factory=_bi.default_config)
    validation: _sim.ValidationConfig = dataclasses.field(default_factory=_sim.default_config)
    frames: int = 6
    frame_size: tuple[int, int] = (360, 480)
    seed: int = 0
    hypotheses: Optional[int] = None
    max_rollouts: Optional[int] = None
    refine: Optional[int] = None
    refine_hypotheses: int = 24

    def __post_init__(self):
        if self.target is not None and self.target not in _obj.CLASSES:
            raise ValueError(f"unknown target class {self.target!r}; expected one of {_obj.CLASSES}")
        if self.side not in ("right", "left", "both", "auto"):
            raise ValueError(f"side must be 'right', 'left', 'both' or 'auto', got {self.side!r}")
        if self.physics not in ("mjx", "c"):
            raise ValueError(f"physics must be 'mjx' or 'c', got {self.physics!r}")
        if int(self.max_candidates) < 1:
            raise ValueError(f"max_candidates must be >= 1, got {self.max_candidates}")
        if self.hypotheses is not None and int(self.hypotheses) < 1:
            raise ValueError(f"hypotheses must be >= 1, got {self.hypotheses}")
        if self.refine is not None and int(self.refine) < 0:
            raise ValueError(f"refine must be >= 0, got {self.refine}")
        if int(self.refine_hypotheses) < 0:
            raise ValueError(f"refine_hypotheses must be >= 0, got {self.refine_hypotheses}")
        if self.max_rollouts is not None and int(self.max_rollouts) < 1:
            raise ValueError(f"max_rollouts must be >= 1, got {self.max_rollouts}")
        if not (math.isfinite(float(self.obstacle_jitter)) and 0.0 <= float(self.obstacle_jitter) <= 0.05):
            raise ValueError(f"obstacle_jitter must be in [0, 0.05] m, got {self.obstacle_jitter}")
        for name in ("neighbour_tilt", "neighbour_shift"):
            if not (math.isfinite(float(getattr(self, name))) and float(getattr(self, name)) > 0):
                raise ValueError(f"{name} must be a positive number, got {getattr(self, name)!r}")
        if not (math.isfinite(float(self.obstacle_margin)) and 0.0 <= float(self.obstacle_margin) <= 0.05):
            raise ValueError(f"obstacle_margin must be in [0, 0.05] m, got {self.obstacle_margin}")
        if not (0.0 <= self.score_threshold <= 1.0):
            raise ValueError(f"score_threshold must be in [0, 1], got {self.score_threshold}")
        if not (0.0 <= self.target_score_threshold <= 1.0):
            raise ValueError(f"target_score_threshold must be in [0, 1], got {self.target_score_threshold}")


def default_config(**overrides) -> PipelineConfig:
    """The documented defaults, with fields replaced by ``overrides``."""
    return dataclasses.replace(PipelineConfig(), **overrides)


@dataclasses.dataclass
class PipelineResult:
    """What the pipeline saw and did (everything JSON-serialisable through :meth:`to_dict`).

    Attributes:
      status: "ok", "nothing_detected", "target_absent", "out_of_reach", "no_ik_solution" or "no_valid_grasp";
        message: why.
      detections: list of dicts (box xyxy pixels, score, label, class_name, and when localized: position,
        yaw, size).
      target: index into ``detections`` of the object grasped (None if none was chosen).
      candidates: list of dicts, one per planned candidate (approach, preshape, ik_error, feasible, and the
        validation verdict fields when validated).
      grasp: the chosen candidate (dict with its wrist pose, joint targets and verdict) or None.
      execution: verdict of the executed grasp (dict) or None; frames: rendered RGB frames [h, w, 3] uint8.
      timings: seconds per stage.
      occupancy: the static boxes of unexplained depth put into the validation (rows ``[cx, cy, cz, hx, hy,
        hz]``, metres; :mod:`jaxhand.perception.occupancy`).
    """

    status: str
    message: str
    detections: list
    target: Optional[int] = None
    candidates: list = dataclasses.field(default_factory=list)
    grasp: Optional[dict] = None
    execution: Optional[dict] = None
    frames: list = dataclasses.field(default_factory=list)
    timings: dict = dataclasses.field(default_factory=dict)
    occupancy: list = dataclasses.field(default_factory=list)

    @property
    def success(self) -> bool:
        return self.status == STATUS_OK and bool(self.execution and self.execution.get("success"))

    def to_dict(self) -> dict:
        return {"status": self.status, "message": self.message, "success": self.success,
                "detections": self.detections, "target": self.target, "candidates": self.candidates,
                "grasp": self.grasp, "execution": self.execution, "timings": self.timings,
                "occupancy": self.occupancy}


def check_frame(rgb, depth, intr: cam.Intrinsics, T_world_cam) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validates an RGB-D frame at the pipeline's entry.

    Args:
      rgb: [H, W, 3] uint8. depth: [H, W] float (metres, z-depth; 0 or NaN = no reading) or None.
      intr: intrinsics of both images (registered). T_world_cam: [4, 4] camera pose, OpenCV axes.

    Returns: (rgb, depth float32 with non-finite readings set to 0, T float64).

    Raises:
      TypeError: rgb not uint8. ValueError: wrong rank or channels, empty image, missing depth, depth or
        intrinsics of another size than the image, depth with no valid reading, bad pose.
    """
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8:
        raise TypeError(f"rgb must be uint8, got dtype {rgb.dtype}")
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must have shape [H, W, 3], got {rgb.shape}")
    if rgb.shape[0] == 0 or rgb.shape[1] == 0:
        raise ValueError(f"rgb is empty: shape {rgb.shape}")
    if depth is None:
        raise ValueError("depth is missing: the pipeline needs a registered depth image to localize objects")
    depth = np.asarray(depth)
    if not np.issubdtype(depth.dtype, np.floating):
        raise TypeError(f"depth must be float metres, got dtype {depth.dtype} (convert millimetres first)")
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"depth shape {depth.shape} does not match the rgb image {rgb.shape[:2]}")
    if (intr.height, intr.width) != rgb.shape[:2]:
        raise ValueError(f"intrinsics are for {intr.height}x{intr.width}, the image is {rgb.shape[0]}x{rgb.shape[1]}")
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    if not np.any(depth > 0):
        raise ValueError("depth has no valid reading (all zero or non-finite)")
    T = np.asarray(T_world_cam, np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_world_cam must be a finite [4, 4] matrix, got shape {T.shape}")
    return rgb, depth, T


def listed(dets: list, score_threshold: float) -> list:
    """Indices of the detections the pipeline considers: score >= ``score_threshold``, a graspable class."""
    return [i for i, d in enumerate(dets) if d["score"] >= score_threshold and d["class_name"] in _obj.CLASSES]


def localize_detections(indices, dets: list, boxes, depth, intr: cam.Intrinsics, T_world_cam, table_z: float):
    """Detections ``indices`` localized as their labels, and a function localizing any box as another class.

    Args: ``dets`` records (a box that cannot be placed gets ``localization_error``), ``boxes [n, 4]`` xyxy
    pixels, the z-depth image, its intrinsics and camera pose, the table height (metres).

    Returns: ``(located, relabel_as)``: ``{index: LocalizedObject}`` and ``relabel_as(index, kind)`` ->
    ``LocalizedObject`` or None when the box has too few depth readings (what :func:`choose_target` takes).
    """
    located = {}
    for i in indices:
        try:
            located[i] = _loc.localize(dets[i]["class_name"], boxes[i], depth, intr, T_world_cam, table_z=table_z)
        except ValueError as e:  # too few depth readings in this box: the object cannot be placed
            dets[i]["localization_error"] = str(e)

    def relabel_as(i, kind):
        try:
            return _loc.relabel(kind, boxes[i], depth, intr, T_world_cam, table_z=table_z)
        except ValueError:
            return None

    return located, relabel_as


def choose_target(dets: list, located: dict, target: Optional[str], relabel_as, score_threshold: float = 0.3,
                  target_score_threshold: float = 0.1) -> tuple[Optional[int], dict]:
    """The detection to grasp (module docstring, "Target choice").

    Args:
      dets: detection records (``class_name``, ``score``); the ones re-localized as the target are updated in
        place (``relabelled_as`` / ``low_score_target`` marks and the new localization).
      located: ``{index: LocalizedObject}`` of the listed detections (updated in place like ``dets``).
      target: class name, or None for any graspable class.
      relabel_as: ``(index, kind) -> LocalizedObject | None``, detection ``index`` localized as ``kind``.
      score_threshold, target_score_threshold: as :class:`PipelineConfig`.

    Returns: ``(index or None, fits)``; ``fits[i]``: whether detection i's geometry fits its (new) label.

    Ranking within the pool: a geometry inside the class's own size ranges (:func:`jaxhand.perception.localize.plausible`
    with ``tol=0``) before one that only fits the widened ranges, then the score. Why: the detector gives a can
    a high cup score when its height and width sit just outside a cup's (seed 5150 scene 89: a can boxed as
    cup 0.69 was grasped while a true cup scored 0.59).
    """
    fits = {i: _loc.plausible(lo) for i, lo in located.items()}

    def _fits_own(i):
        """Whether detection ``i`` (listed or not) fits its own label; unlocalizable boxes count as fitting."""
        if i in fits:
            return fits[i]
        lo = relabel_as(i, dets[i]["class_name"]) if dets[i]["class_name"] in _obj.CLASSES else None
        return lo is None or _loc.plausible(lo)

    if target is None:
        pool = [i for i in located if fits[i]] or list(located)
    else:
        named = [i for i in located if dets[i]["class_name"] == target]
        pool = [i for i in named if fits[i]]

        def as_target(idx, **mark):
            """Detections ``idx`` localized as the target class; those that fit it replace their entries."""
            found = {i: lo_t for i in idx if (lo_t := relabel_as(i, target)) is not None and _loc.plausible(lo_t)}
            for i, lo_t in found.items():
                located[i], fits[i] = lo_t, True
                dets[i].update(lo_t.to_dict(), **mark)
            return list(found)

        if not pool:
            # another label whose geometry contradicts it but fits the target (e.g. a cube boxed as a ball),
            # unless another box on the same object fits its own label (not the target's): that object is
            # explained, and one of its boxes measured small is not the target (seed 9494 scene 21: a can
            # boxed twice as "can", once measured 4.3 cm wide, which fit a cup and outscored the true cup).
            # target_choice_eval.py on the nine seeds used before (862 scenes): that scene fixed, no other
            # choice changed; on fresh seed 1313 (97): one wrong choice fixed (scene 95), one right one lost
            # (scene 7: a cup's "can" box, 7.3 cm wide and 9.4 cm tall, fits a can as well as a cup).
            explained = {j for j in located if fits[j] and dets[j]["class_name"] != target}
            pool = as_target([i for i in located if i not in named and not fits[i]
                              and not any(j != i and _same_object(located[i], located[j]) for j in explained)],
                             relabelled_as=target)
        low = [i for i, d in enumerate(dets) if target_score_threshold <= d["score"] < score_threshold]
        if not pool:
            # the named class below the listing threshold, confirmed by the depth
            pool = as_target([i for i in low if dets[i]["class_name"] == target], low_score_target=True)
        if not pool:
            # another label below the listing threshold whose box fits the target (and so not its own label)
            pool = as_target([i for i in low if dets[i]["class_name"] != target and not _fits_own(i)],
                             relabelled_as=target, low_score_target=True)
        # A named box whose depth contradicts the class is not taken: on 479 scenes of five seeds
        # (experiments/target_choice_eval.py) all 8 such choices lay 3.6-19 cm from any true object of the class.
    if not pool:
        return None, fits
    strict = {i: _loc.plausible(located[i], tol=0.0) for i in pool}
    return max(pool, key=lambda i: (strict[i], dets[i]["score"])), fits


def _hand(side: str):
    """The hand of ``side`` ("right" / "left"), or the (right, left) pair for "both"."""
    from jaxhand.kinematics.hand import paper_hand

    return (paper_hand("right"), paper_hand("left")) if side == "both" else paper_hand(side)


_GRASP_KEYS = (("wrist_pos", "wrist_pos"), ("wrist_quat", "wrist_quat"), ("approach_dir", "approach"),
               ("q_pre", "q_pre"), ("q_close", "q_close"))


def _grasp_fields(c1) -> dict:
    """A chosen candidate ``[1]``'s wrist pose and joint targets as lists (``[right, left]`` pairs of a two-hand
    candidate), keyed as in ``PipelineResult.grasp``."""
    parts = c1.hands() if isinstance(c1, _sim.BimanualCandidates) else (c1,)
    out = {k: [np.asarray(getattr(p, f)[0]).tolist() for p in parts] for k, f in _GRASP_KEYS}
    return {k: v[0] for k, v in out.items()} if len(parts) == 1 else out


def grasp_candidates(grasp: dict):
    """The candidate ``[1]`` of a ``PipelineResult.grasp`` record (from its JSON form too), to execute again:
    :class:`jaxhand.sim.GraspCandidates`, or :class:`jaxhand.sim.BimanualCandidates` when ``hand`` is "both"."""
    def one(h=None):
        return _sim.GraspCandidates(*(np.asarray(grasp[k] if h is None else grasp[k][h], np.float32)[None]
                                      for k, _ in _GRASP_KEYS))
    return _sim.BimanualCandidates(one(0), one(1)) if grasp.get("hand") == "both" else one()


def _pad_to(cands: _sim.GraspCandidates, n: int) -> _sim.GraspCandidates:
    idx = np.arange(n) % cands.batch_size
    return cands[idx]


class _Clock:
    def __init__(self, progress: Optional[Callable[[str], None]]):
        self.timings: dict[str, float] = {}
        self.progress = progress

    def stage(self, name: str, fn, *args, **kwargs):
        if self.progress:
            self.progress(name)
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        out = jax.block_until_ready(out) if isinstance(out, jax.Array) else out
        # A stage run again (the second hand's plan and validation) adds to its time.
        self.timings[name] = round(self.timings.get(name, 0.0) + time.perf_counter() - t0, 4)
        return out


def _validator(hand, spec, pos, yaw, vcfg, obstacles=(), static_boxes=()) -> _sim.GraspValidator:
    return _sim.GraspValidator(hand, spec, pos, _yaw_quat(yaw), vcfg, obstacles=obstacles, static_boxes=static_boxes)


def _footprint(spec, pos) -> tuple:
    """``(xy, r, top_z)`` of an object's vertical bounding cylinder, visual parts (a cup's handle) included."""
    e = _obj.object_half_extents(spec, visual=True)
    return (np.asarray(pos, np.float64)[:2], float(np.hypot(e[0], e[1])), float(pos[2] + e[2]))


def _verdicts(res: _sim.ValidationResult, n: int) -> list[dict]:
    """The first ``n`` verdicts as plain dicts (one device-to-host copy)."""
    d = res.numpy()
    return [{k: (bool(v[i]) if v.dtype == bool else float(v[i])) for k, v in d.items()} for i in range(n)]


def run(rgb, depth, intr: cam.Intrinsics, T_world_cam, detector=None, config: PipelineConfig | None = None, *,
        detections: Optional[dict] = None, table_z: Optional[float] = None, ground_truth=None,
        progress: Optional[Callable[[str], None]] = None) -> PipelineResult:
    """Runs the pipeline on one RGB-D frame (module docstring).

    Args:
      rgb, depth, intr, T_world_cam: the frame (see :func:`check_frame`).
      detector: a ``jaxdet.Detector`` whose class names are object classes; or None with ``detections``.
      config: :class:`PipelineConfig`.
      detections: precomputed detections (dict with ``boxes [n, 4]``, ``scores [n]``, ``class_names [n]``),
        e.g. from another detector; used instead of ``detector``.
      table_z: the table height (metres); estimated from the depth when None.
      ground_truth: optional callable ``(LocalizedObject) -> (ObjectSpec, pos [3], yaw[, others]) | None``
        giving the simulator's true object for the execution stage, and optionally ``others``, a list of
        ``(ObjectSpec, pos [3], yaw)`` of the other objects on the table (obstacles during the execution);
        None executes on the perceived object among the perceived obstacles.
      progress: optional callable receiving each stage name as it starts.

    Returns: :class:`PipelineResult`.

    Raises: TypeError / ValueError for bad frames or arguments (see :func:`check_frame`).
    """
    cfg = default_config() if config is None else config
    rgb, depth, T = check_frame(rgb, depth, intr, T_world_cam)
    if detector is None and detections is None:
        raise ValueError("pass a detector or precomputed detections")
    clock = _Clock(progress)
    det = clock.stage("detect", detector.detect, rgb) if detections is None else detections
    boxes = np.asarray(det["boxes"], np.float32).reshape(-1, 4)
    scores = np.asarray(det["scores"], np.float32).reshape(-1)
    names = list(det["class_names"])
    dets = [{"box": [float(v) for v in b], "score": float(s), "class_name": n}
            for b, s, n in zip(boxes, scores, names)]
    keep = listed(dets, cfg.score_threshold)
    result = PipelineResult(status=STATUS_OK, message="", detections=dets, timings=clock.timings)
    if not keep:
        result.status, result.message = STATUS_NOTHING, (
            f"no object of a graspable class {_obj.CLASSES} scored >= {cfg.score_threshold}")
        return result

    def localize_all():
        tz = _depth.estimate_support_z(depth, intr, T) if table_z is None else float(table_z)
        return (tz,) + localize_detections(keep, dets, boxes, depth, intr, T, tz)

    tz, located, relabel_as = clock.stage("localize", localize_all)
    for i, lo in located.items():
        dets[i].update(lo.to_dict())
    target, fits = choose_target(dets, located, cfg.target, relabel_as, cfg.score_threshold,
                                 cfg.target_score_threshold)
    if target is None:
        seen = sorted({dets[i]["class_name"] for i in keep})
        named = [i for i in located if dets[i]["class_name"] == cfg.target]
        result.status, result.message = STATUS_NO_TARGET, (
            f"target class {cfg.target!r} not among the localized detections {seen}" if not named else
            f"no {cfg.target} found: the {len(named)} detection(s) labelled {cfg.target!r} (best score "
            f"{max(dets[i]['score'] for i in named):.2f}) measure a size that does not fit a {cfg.target} "
            f"(height {', '.join(f'{located[i].height * 100:.1f}' for i in named)} cm), and no other box fits one")
        return result
    result.target = target
    lo = located[target]
    homes = {"right": cfg.home_xy, "left": cfg.left_home_xy}
    dists = {sd: float(np.linalg.norm(lo.position[:2] - np.asarray(homes[sd], np.float64))) for sd in homes}
    reach = {sd: dists[sd] <= cfg.reach for sd in homes}
    reach["both"] = reach["right"] and reach["left"]
    if cfg.side == "auto":
        # both hands at once only where a two-hand grasp is planned: it comes last, after each hand alone
        sides = ("right", "left") + (("both",) if lo.kind in _bi.BIMANUAL_KINDS else ())
    else:
        sides = (cfg.side,)
    within = [sd for sd in sides if reach[sd]]
    if not within:
        named = ("right", "left") if cfg.side in ("auto", "both") else (cfg.side,)
        where = " and ".join(f"{dists[sd]:.2f} m from the {sd} hand's home" for sd in named)
        result.status, result.message = STATUS_UNREACHABLE, (
            f"the {lo.kind} is {where}, beyond the reach of {cfg.reach:.2f} m"
            + (" (a grasp with both hands needs both within reach)" if cfg.side == "both" else ""))
        return result

    gcfg = dataclasses.replace(cfg.grasp, table_z=tz)
    bcfg = dataclasses.replace(cfg.bimanual, table_z=tz)
    vcfg = dataclasses.replace(cfg.validation, table_z=tz)
    K = (6 if cfg.physics == "c" else 1) if cfg.hypotheses is None else int(cfg.hypotheses)
    rollouts = (256 if cfg.physics == "c" else 64) if cfg.max_rollouts is None else int(cfg.max_rollouts)
    n_max = max(1, min(int(cfg.max_candidates), rollouts // K))
    use_obs = (cfg.physics == "c") if cfg.obstacles is None else bool(cfg.obstacles)
    obstacles = _perceived_obstacles(located, target, dets, fits, relabel_as) if use_obs else []
    use_occ = use_obs if cfg.occupancy is None else bool(cfg.occupancy)
    static = np.zeros((0, 6))
    if use_occ:
        keep_out = [_footprint(lo.spec, lo.position)] + [_footprint(sp, p) for sp, p, _ in obstacles]
        static = _occ.unexplained_boxes(depth, intr, T, tz, lo.position[:2], keep_out)
    result.occupancy = static.tolist()
    perceived_obstacles, obstacles = obstacles, _padded(obstacles, cfg.obstacle_margin)
    hyps = _loc.hypotheses(lo, K, np.random.default_rng([int(cfg.seed), 7]), vary_size=cfg.physics == "c")

    def attempt(side):
        """Plan, validate and choose with one hand: ``(status, message, hand, chosen [1] candidates | None)``;
        the candidates go to ``result.candidates`` with their hand."""
        hand = _hand(side)
        key = jax.random.PRNGKey(cfg.seed)
        if side == "both":
            if lo.kind not in _bi.BIMANUAL_KINDS:
                return STATUS_NO_IK, (f"grasps with both hands are planned for {_bi.BIMANUAL_KINDS} only, "
                                      f"not for a {lo.kind}"), hand, None
            plan = clock.stage("plan", _bi.plan_bimanual, *hand, lo.spec, lo.position, lo.yaw, bcfg,
                               right_home_xy=cfg.home_xy)
        else:
            plan = clock.stage("plan", _grasp.plan_grasps, hand, lo.spec, lo.position, lo.yaw, gcfg, key=key)
        first = len(result.candidates)
        result.candidates.extend({"hand": side, "approach": str(plan.approach_kind[j]),
                                  "preshape": str(plan.preshape[j]), "wrap": float(plan.wrap[j]),
                                  "ik_error": float(plan.ik_error[j]), "feasible": bool(plan.feasible[j])}
                                 for j in range(len(plan.feasible)))
        feas = np.flatnonzero(plan.feasible)
        near = np.flatnonzero(~plan.feasible & plan.table_clear & (plan.ik_error <= cfg.near_ik_error))
        if side == "both":
            near = near[:0]             # a clamp is infeasible only by the table or a clash of the hands
            if feas.size == 0:
                return STATUS_NO_IK, (
                    f"no two-hand clamp of the {lo.kind} keeps both hands clear of the table and of each other "
                    f"({int(np.sum(plan.table_clear))} of {len(plan.feasible)} clear the table; the widest gap "
                    "between the hands among them "
                    f"{float(np.max(plan.hand_gap[plan.table_clear], initial=-np.inf)) * 1000:.1f} mm)"), hand, None
        if feas.size == 0 and near.size == 0:
            return STATUS_NO_IK, (
                f"the {lo.kind} is within reach of the {side} hand, but no grasp candidate's fingertip targets "
                f"are reachable by it: best IK error {float(np.min(plan.ik_error)) * 1000:.1f} mm over "
                f"{len(plan.feasible)} candidates (feasible: <= {gcfg.max_ik_error * 1000:.1f} mm)"), hand, None
        order = np.concatenate([feas[np.argsort(plan.ik_error[feas], kind="stable")],
                                near[np.argsort(plan.ik_error[near], kind="stable")]])[:n_max]
        n = len(order)
        # MJX compiles once per batch size: pad to the fixed size. The C engine has nothing to compile per size
        # that a new object does not recompile anyway, so it simulates only the real candidates.
        cands = _pad_to(plan.candidates[order], n_max) if cfg.physics == "mjx" else plan.candidates[order]

        def validate_on(hyps_, cands_, stream, nominal_first):
            """Verdicts [len(hyps_), B] of ``cands_`` on the object hypotheses, among the same obstacles (or,
            with ``obstacle_jitter``, the obstacles shifted per hypothesis by draws from PRNG ``stream``, the
            first hypothesis's left in place when ``nominal_first``)."""
            per = None
            if cfg.obstacle_jitter > 0 and cfg.physics == "c" and obstacles:
                rng = np.random.default_rng([int(cfg.seed), stream])
                per = [obstacles if (nominal_first and k == 0) else
                       _jittered(obstacles, cfg.obstacle_jitter, rng, (lo.spec, lo.position))
                       for k in range(len(hyps_))]
            v = _sim.RobustValidator(hand, [(s_, p_, _yaw_quat(y_)) for s_, p_, y_ in hyps_], vcfg,
                                     obstacles=obstacles, static_boxes=static, hypothesis_obstacles=per)
            return v.validate_mjx(cands_) if cfg.physics == "mjx" else v.validate_c(cands_)

        def validate():
            if K == 1:   # the perceived object only: the plain validator, verdicts as [1, B]
                v = _validator(hand, lo.spec, lo.position, lo.yaw, vcfg, obstacles, static)
                r = v.validate_mjx(cands) if cfg.physics == "mjx" else v.validate_c(cands)
                return jax.tree.map(lambda x: x[None], r)
            return validate_on(hyps, cands, 9, nominal_first=True)

        res = clock.stage("validate", validate)
        d = res.numpy()                                             # [K, B] each, one device-to-host copy
        succ = d["success"][:, :n]
        margin = verdict_margins(d, vcfg)[:, :n]                    # [K, n]
        calm = spared(d, cfg.neighbour_tilt, cfg.neighbour_shift)[:, :n]
        prefer = calm if cfg.spare_neighbours else None
        verdicts = [{k: (bool(v[0, i]) if v.dtype == bool else float(v[0, i])) for k, v in d.items()}
                    for i in range(n)]
        held = succ.mean(axis=0)
        worst = margin.min(axis=0)
        for k, j in enumerate(order):
            result.candidates[first + j].update({"validated": True, **verdicts[k],
                                                 "hypotheses_held": float(held[k]), "worst_margin": float(worst[k]),
                                                 "neighbours_spared": float(calm[:, k].mean())})
        # Best: held on the most object hypotheses, then the largest worst-case margin to the success bounds
        # over the hypotheses, then the smaller IK error (margin_choice; spare_neighbours ranks by the
        # hypotheses held with the neighbours left standing first).
        best = margin_choice(succ, margin, plan.ik_error[order], prefer=prefer)
        if best < 0:
            who = "with both hands" if side == "both" else f"of the {side} hand"
            return STATUS_NO_GRASP, (f"none of the {n} validated candidates {who} held the {lo.kind} "
                                     f"in simulation (on any of {K} object hypotheses)"), hand, None
        K_all, held_best = K, float(held[best])
        M_req = (8 if cfg.physics == "c" and K > 1 else 0) if cfg.refine is None else int(cfg.refine)
        M = min(M_req, int(np.sum(succ.sum(axis=0) > 0)))
        if M > 0 and cfg.refine_hypotheses > 0:
            # Second look at the M best: with 42 candidates judged on 6 hypotheses, a fragile grasp reaches 6 of
            # 6 by luck often enough to win (experiments/results/pipeline.md). Fresh draws, the same perception.
            keys = (plan.ik_error[order], -worst, -succ.sum(axis=0))
            if prefer is not None:
                keys += (-(succ & prefer).sum(axis=0),)
            rank = np.lexsort(keys)[:M]
            K2 = int(cfg.refine_hypotheses)
            hyps2 = _loc.hypotheses(lo, K2 + 1, np.random.default_rng([int(cfg.seed), 8]),
                                    vary_size=cfg.physics == "c")[1:]

            def refine():
                c2 = plan.candidates[order[rank]]
                c2 = _pad_to(c2, M_req) if cfg.physics == "mjx" else c2      # one MJX compile per M_req
                return validate_on(hyps2, c2, 10, nominal_first=False)

            d2 = {k: v[:, :M] for k, v in clock.stage("refine", refine).numpy().items()}
            succ2 = np.concatenate([succ[:, rank], d2["success"]], 0)              # [K + K2, M]
            margin2 = np.concatenate([margin[:, rank], verdict_margins(d2, vcfg)], 0)
            calm2 = np.concatenate([calm[:, rank], spared(d2, cfg.neighbour_tilt, cfg.neighbour_shift)], 0)
            held2 = succ2.mean(axis=0)
            for r, k in enumerate(rank):
                result.candidates[first + order[k]].update({"refine_held": float(held2[r]),
                                                            "refine_worst_margin": float(margin2[:, r].min())})
            b2 = margin_choice(succ2, margin2, plan.ik_error[order[rank]],
                               prefer=calm2 if cfg.spare_neighbours else None)
            if b2 >= 0:
                best, K_all, held_best = int(rank[b2]), K + K2, float(held2[b2])
        j = int(order[best])
        c1 = plan.candidates[np.array([j])]
        result.grasp = {"candidate": first + j, "approach": str(plan.approach_kind[j]),
                        "preshape": str(plan.preshape[j]), "wrap": float(plan.wrap[j]),
                        "ik_error": float(plan.ik_error[j]), "feasible": bool(plan.feasible[j]),
                        **_grasp_fields(c1), "validation": verdicts[best],
                        "neighbours_spared": float(calm[:, best].mean()), "hypotheses": K_all,
                        "hypotheses_held": held_best,
                        "hand": side}
        return STATUS_OK, "", hand, c1

    failures = []
    for side in within:
        status, message, hand, c1 = attempt(side)
        if status == STATUS_OK:
            break
        failures.append((status, message))
    else:
        # the furthest any hand got decides the status (a grasp validated and failed beats no IK solution)
        status = STATUS_NO_GRASP if any(f[0] == STATUS_NO_GRASP for f in failures) else STATUS_NO_IK
        result.status, result.message = status, "; ".join(m for _, m in failures)
        return result

    truth = ground_truth(lo) if ground_truth is not None else None
    if truth is not None:
        spec, pos, yaw = truth[:3]
        ex_obs = [(o[0], o[1], _yaw_quat(o[2])) for o in truth[3]] if len(truth) > 3 else []
    else:
        spec, pos, yaw, ex_obs = lo.spec, lo.position, lo.yaw, perceived_obstacles
    ex_static = static if truth is None else ()     # the true scene has its true objects instead
    ex = clock.stage("execute", execute_grasp, hand, spec, pos, yaw, c1, vcfg, frames=cfg.frames,
                     frame_size=cfg.frame_size, obstacles=ex_obs, static_boxes=ex_static)
    result.execution = {"on": "ground_truth" if truth is not None else "perceived",
                        "obstacles": len(ex_obs), **ex["verdict"]}
    result.frames = ex["frames"]
    return result


def verdict_margins(verdicts: dict, vcfg: _sim.ValidationConfig) -> np.ndarray:
    """How far each simulated grasp stayed inside the validation's success bounds (:mod:`jaxhand.sim`),
    as the smallest of its normalized margins:

      lift          ``(lift - min_lift) / (lift_height - min_lift)``;
      displacement  ``(max_displacement - displacement) / max_displacement``;
      penetration   ``(max_penetration - penetration) / max_penetration``;
      table         ``(max_table_penetration - table_penetration) / max_table_penetration`` (or / 5 mm if
                    that bound is 0);

    each clipped to [-1, 1]; an unstable or invalid run gets -1. Positive means every bound held with that
    fraction of room; the verdict's ``success`` is exactly ``margin >= 0`` up to the bounds' equality cases.

    Args:
      verdicts: dict of arrays ``[...]`` with the fields of :class:`jaxhand.sim.ValidationResult`
        (``lift``, ``displacement``, ``penetration``, ``table_penetration`` in metres, ``unstable``,
        ``invalid`` bool), e.g. ``ValidationResult.numpy()``.
      vcfg: the :class:`jaxhand.sim.ValidationConfig` the verdicts were made with.

    Returns: float64 array of the fields' shape.
    """
    f = lambda k: np.asarray(verdicts[k], np.float64)
    span_lift = max(vcfg.lift_height - vcfg.min_lift, 1e-6)
    tab = vcfg.max_table_penetration if vcfg.max_table_penetration > 0 else 0.005
    terms = np.stack([(f("lift") - vcfg.min_lift) / span_lift,
                      (vcfg.max_displacement - f("displacement")) / vcfg.max_displacement,
                      (vcfg.max_penetration - f("penetration")) / vcfg.max_penetration,
                      (vcfg.max_table_penetration - f("table_penetration")) / tab])
    m = np.min(np.clip(np.nan_to_num(terms, nan=-1.0), -1.0, 1.0), axis=0)
    bad = np.asarray(verdicts["unstable"], bool) | np.asarray(verdicts["invalid"], bool)
    return np.where(bad, -1.0, m)


def margin_choice(success, margin, ik_error, prefer=None) -> int:
    """Index of the grasp to execute from verdicts on K object hypotheses: the most hypotheses held, then
    the largest worst-case margin over all K hypotheses (:func:`verdict_margins`; a grasp that held the
    perceived object with 1 mm of penetration to spare loses to one with 5 mm), then the smaller IK error.

    Why the margin: the executed object differs from every hypothesis (its friction, mass and exact shape
    are unseen), and grasps at a bound's edge on the hypotheses pass or fail on the true object by chance
    (experiments/results/pipeline.md: cups pressed to 10.2 mm against the 10 mm penetration bound).

    Args:
      success: ``[K, B]`` bool. margin: ``[K, B]`` float. ik_error: ``[B]`` metres.
      prefer: optional ``[K, B]`` bool (e.g. :func:`spared`): ranked first by the hypotheses held where it
        holds too, then as above.

    Returns: candidate index, or -1 when no candidate held on any hypothesis.
    Raises: ValueError for mismatched shapes.
    """
    s = np.asarray(success, bool)
    m = np.asarray(margin, np.float64)
    e = np.asarray(ik_error, np.float64)
    if s.ndim != 2 or m.shape != s.shape or e.shape != (s.shape[1],):
        raise ValueError(f"success and margin must be [K, B] and ik_error [B], got {s.shape}, {m.shape}, {e.shape}")
    count = s.sum(axis=0)
    if not np.any(count > 0):
        return -1
    worst = m.min(axis=0)
    keys = (e, -worst, -count)
    if prefer is not None:
        p = np.asarray(prefer, bool)
        if p.shape != s.shape:
            raise ValueError(f"prefer must be [K, B] like success, got {p.shape}")
        keys += (-(s & p).sum(axis=0),)
    order = np.lexsort(keys)          # last key is primary
    return int(order[0])


def spared(verdicts: dict, tilt: float = 0.5, shift: float = 0.02) -> np.ndarray:
    """Whether each simulated grasp left the neighbours in place: no obstacle ended leaning more than ``tilt``
    radians nor moved more than ``shift`` metres on the table (``neighbour_tilt`` / ``neighbour_shift`` of
    :class:`jaxhand.sim.ValidationResult`; an unstable run's NaN counts as disturbed). Bool array of the
    fields' shape."""
    t = np.asarray(verdicts["neighbour_tilt"], np.float64)
    d = np.asarray(verdicts["neighbour_shift"], np.float64)
    return (t <= tilt) & (d <= shift)


def _yaw_quat(yaw: float) -> tuple:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _radius(lo) -> float:
    return float(np.max(_obj.object_half_extents(lo.spec)[:2]))


def _same_object(a, b) -> bool:
    """Whether two localized boxes are on one physical object: their centres lie within the larger of the two
    objects' radii (horizontally; soft-NMS leaves overlapping boxes of different classes on one object)."""
    return bool(np.linalg.norm(a.position[:2] - b.position[:2]) < max(_radius(a), _radius(b)))


def _perceived_obstacles(located: dict, target: int, dets: list, fits: dict, relabel=None) -> list:
    """The other localized objects as validation obstacles ``(spec, pos, quat)``, one per physical object.

    Detections are taken in score order; one whose centre lies within the larger of the two objects' radii of
    the target or of an object already found is another box on that object (soft-NMS leaves overlapping boxes
    of different classes on one object) and joins it. Each object is then modelled with its highest-scoring
    label whose measured geometry fits that class (``fits``: :func:`jaxhand.perception.localize.plausible`), as the
    target is: a wrong neighbour shape (a bowl modelled as a cup, a cube as a ball) lets grasps pass in the
    validation that hit the real neighbour. If no label of the object fits, ``relabel(i, kind)`` (a
    :class:`jaxhand.perception.localize.LocalizedObject` of detection ``i`` as ``kind``, or None) is tried for the other
    classes in :data:`jaxhand.world.objects.CLASSES` order and the first that fits is used; else the top label."""
    from jaxhand.world.objects import CLASSES

    leads, groups = [located[target]], [None]       # group None: boxes on the target itself
    for i in sorted(located, key=lambda i: -dets[i]["score"]):
        if i == target:
            continue
        lo = located[i]
        near = [k for k, ld in enumerate(leads) if _same_object(lo, ld)]
        if near:
            if groups[near[0]] is not None:
                groups[near[0]].append(i)
            continue
        leads.append(lo)
        groups.append([i])
    out = []
    for g in groups[1:]:
        pick = next((located[i] for i in g if fits.get(i, True)), None)
        if pick is None and relabel is not None:
            tried = {located[i].kind for i in g}
            for kind in CLASSES:
                lo_k = None if kind in tried else relabel(g[0], kind)
                if lo_k is not None and _loc.plausible(lo_k):
                    pick = lo_k
                    break
        pick = located[g[0]] if pick is None else pick
        out.append((pick.spec, pick.position, _yaw_quat(pick.yaw)))
    return out


def _jittered(obstacles: list, sigma: float, rng: np.random.Generator, target) -> list:
    """The obstacles ``(spec, pos, quat)`` each moved by a horizontal offset drawn from N(0, sigma^2) per axis
    (clipped at 2 sigma), for validating among neighbours whose exact place is uncertain. A draw that would
    bring its bounding cylinder into the target's (``target = (spec, pos)``) or another obstacle's, closer than
    the perceived scene has them, is drawn again (up to 8 times, then the obstacle stays put): a simulation must
    not start with bodies inside each other."""
    feet = [_footprint(sp, p) for sp, p, _ in obstacles]
    t_xy, t_r, _ = _footprint(*target)
    out = []
    for i, (spec, pos, quat) in enumerate(obstacles):
        xy, r, _ = feet[i]
        new = np.asarray(pos, np.float64)
        for _ in range(8):
            d = np.clip(rng.normal(0.0, sigma, 2), -2 * sigma, 2 * sigma)
            c = xy + d
            # apart by the bounding cylinders, or at least no closer than the perceived scene put them
            clear = np.linalg.norm(c - t_xy) >= min(r + t_r, np.linalg.norm(xy - t_xy)) and all(
                np.linalg.norm(c - f[0]) >= min(r + f[1], np.linalg.norm(xy - f[0]))
                for j, f in enumerate(feet) if j != i)
            if clear:
                new = new + np.array([d[0], d[1], 0.0])
                break
        out.append((spec, new, quat))
    return out


def _padded(obstacles: list, margin: float) -> list:
    """Obstacles ``(spec, pos, quat)`` grown by ``margin`` (:func:`jaxhand.world.objects.inflated`), each body
    raised by what its half height grew so that it still stands on the table."""
    out = []
    for spec, pos, quat in obstacles:
        big = _obj.inflated(spec, margin)
        dz = _obj.object_half_height(big) - _obj.object_half_height(spec)
        out.append((big, np.asarray(pos, np.float64) + np.array([0.0, 0.0, dz]), quat))
    return out


def execute_grasp(hand, spec, pos, yaw, cand: _sim.GraspCandidates, vcfg: _sim.ValidationConfig, *,
                  frames: int = 6, frame_size=(360, 480), obstacles=(), static_boxes=()) -> dict:
    """Runs one candidate (``hand`` a ``HandModel`` and ``cand`` :class:`jaxhand.sim.GraspCandidates` ``[1]``, or
    ``hand`` the (right, left) pair and ``cand`` :class:`jaxhand.sim.BimanualCandidates` ``[1]``) once on MuJoCo's C
    engine on the given object (and ``obstacles``, ``(spec, pos,
    quat)`` of the other objects on the table; ``static_boxes``, ``[M, 6]`` fixed boxes) and renders ``frames``
    RGB frames evenly over the schedule (first and last included). The verdict comes from the same run, with
    the validation's criteria and checkpoint conventions (:meth:`jaxhand.sim.GraspValidator.run_c`), so it
    equals ``validate_c`` on that model.

    Returns: dict ``verdict`` (the validation fields of that run) and ``frames`` (list of uint8 [h, w, 3]).
    """
    import mujoco

    v = _validator(hand, spec, pos, yaw, vcfg, obstacles, static_boxes)
    m = v.model_c
    d = mujoco.MjData(m)
    ctrl = np.asarray(v.controls(cand), np.float64)[0]
    d.qpos[:] = np.asarray(v.initial_qpos(cand), np.float64)[0]
    ck = list(v.config.checkpoints)
    rec_q = np.zeros((len(ck), m.nq))
    rec_p = np.zeros(len(ck))
    vmax, reset = 0.0, False
    adrs = v._sensor_adrs
    out = []
    at = set(np.linspace(0, v.T - 1, frames).round().astype(int).tolist()) if frames > 0 else set()
    h, w = frame_size
    renderer = mujoco.Renderer(m, h, w) if frames > 0 else None
    cam_ = mujoco.MjvCamera()
    cam_.lookat[:] = np.asarray(pos, np.float64) + np.array([0.0, 0.0, 0.05])
    cam_.distance, cam_.azimuth, cam_.elevation = 0.55, 135.0, -25.0
    try:
        for t in range(v.T):
            if t in at:
                src = d
                if t == 0:
                    # body poses exist only after a forward pass (mj_step makes them for t > 0): render a
                    # forwarded copy, so the run itself stays bit-identical to the validation's
                    src = mujoco.MjData(m)
                    src.qpos[:] = d.qpos
                    mujoco.mj_forward(m, src)
                renderer.update_scene(src, cam_)
                out.append(renderer.render().copy())
            d.ctrl[:] = ctrl[t]
            mujoco.mj_step(m, d)
            # checkpoint k = state after k steps (recorded after step k); its contact sensor is computed by
            # step k + 1 at that state (as run_c reads rollout rows k - 1 and k)
            for i, c in enumerate(ck):
                if t + 1 == c:
                    rec_q[i] = d.qpos
                if t == c:     # the deepest of each hand's hand-object contacts
                    rec_p[i] = max([max(-d.sensordata[a + 1], 0.0) if d.sensordata[a] > 0 else 0.0 for a in adrs])
            vel = np.abs(d.qvel)
            vmax = max(vmax, float(vel.max())) if np.all(np.isfinite(vel)) else math.inf
            reset |= abs(d.time - (t + 1) * m.opt.timestep) > 0.5 * m.opt.timestep
    finally:
        if renderer is not None:
            renderer.close()
    bad = np.asarray(v._c_inputs(cand.checked())[2])
    records = dict(qpos=rec_q[None].astype(np.float32), penetration=rec_p[None].astype(np.float32),
                   max_speed=np.array([vmax], np.float32), reset=np.array([reset]), invalid=bad[:1])
    verdict = _verdicts(v.evaluate(records), 1)[0]
    return {"verdict": verdict, "frames": out}
