"""Pipeline settings (:class:`PipelineConfig`), the statuses a run ends with, and the settings resolved once per
frame (:class:`FrameSettings`: the table height copied into the planners' and the validation's configs, the
engine's defaults for hypotheses, batch sizes, obstacles and refinement)."""
from __future__ import annotations

import dataclasses
import importlib.util
import math
from typing import Optional

from jaxhand import sim as _sim
from jaxhand.planning import bimanual as _bi
from jaxhand.planning import grasp as _grasp
from jaxhand.world import objects as _obj

__all__ = ["PipelineConfig", "default_config", "FrameSettings", "resolve", "STATUS_OK", "STATUS_NOTHING",
           "STATUS_NO_TARGET", "STATUS_UNREACHABLE", "STATUS_NO_IK", "STATUS_NO_GRASP",
           "STATUS_IMPOSSIBLE"]

STATUS_OK = "ok"
STATUS_NOTHING = "nothing_detected"
STATUS_NO_TARGET = "target_absent"
STATUS_UNREACHABLE = "out_of_reach"
STATUS_NO_IK = "no_ik_solution"
STATUS_NO_GRASP = "no_valid_grasp"
STATUS_IMPOSSIBLE = "impossible_geometry"
"""The perceived scene cannot be what the camera saw (:mod:`jaxhand.pipeline.checks`): never a success."""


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
        while a named class's best box that the depth confirms is the answer to "where is the cup" (a cup's
        box can score just under 0.3 while another label scores higher on the same cup). 1.0 turns it off.
      side: "right", "left", "both" or "auto" (default): which hand grasps. "auto" tries the right hand, then
        the left one when the target is beyond the right hand's reach or the right hand finds no IK-feasible or
        validated grasp (targets 0.61-0.63 m from the right hand's home lie 0.27-0.31 m from the left's),
        then both hands at once for a cube within both hands' reach. The
        left hand plans as the right hand's mirror image (:func:`jaxhand.planning.grasp.plan_grasps`). "both": only
        two-hand clamps (:func:`jaxhand.planning.bimanual.plan_bimanual`; cubes only, else "no IK solution").
      physics: "mjx", "c" or "warp" (the validation engine, :data:`jaxhand.sim.ENGINES`; "warp": MJX on MuJoCo
        Warp, with the ``warp`` extra, fast on an NVIDIA GPU; it runs as "mjx" does, fixed batches on one model).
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
        ``experiments/results/pipeline/pipeline.md``). Every candidate record carries ``neighbours_spared``.
      obstacle_margin: metres the perceived neighbours grow by in the validation model
        (:func:`jaxhand.world.objects.inflated`), a collision padding for what perception gets wrong about them: a
        neighbour's rim measured 2 mm small turns a 5 mm gap the real fingers cannot pass into a 7 mm one the
        simulated fingers do (grasps that held every hypothesis among the perceived neighbours failed among the
        true ones). The execution stage never sees the padding.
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
        if self.physics not in _sim.ENGINES:
            raise ValueError(f"physics must be one of {', '.join(repr(e) for e in _sim.ENGINES)}, "
                             f"got {self.physics!r}")
        if self.physics == "warp" and importlib.util.find_spec("warp") is None:
            raise ValueError("physics='warp' needs NVIDIA Warp (warp-lang), which is not installed: "
                             "pip install -e '.[warp]'")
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


@dataclasses.dataclass(frozen=True)
class FrameSettings:
    """A :class:`PipelineConfig` resolved for one frame: every choice that depends on the engine or on the
    frame's table height made once, here, and read by the stages.

    Attributes:
      config: the :class:`PipelineConfig` itself.
      table_z: metres, the table height of this frame.
      grasp, bimanual, validation: the planners' and the validation's configs with ``table_z`` set.
      engine: "mjx", "c" or "warp" (``config.physics``).
      hypotheses: K, object hypotheses per validation (``config.hypotheses``; default 6 on C, 1 on MJX).
      max_batch: candidates per validation: ``max_candidates``, at most ``max_rollouts // K`` (default
        rollouts 256 on C, 64 on MJX), at least 1.
      obstacles, occupancy: whether the perceived neighbours / static boxes of unexplained depth enter the
        validation model (default: on for C, off for MJX).
      refine: M, candidates validated again on fresh hypotheses (default 8 on C with K > 1, else 0).
    """

    config: "PipelineConfig"
    table_z: float
    grasp: _grasp.GraspConfig
    bimanual: _bi.BimanualConfig
    validation: _sim.ValidationConfig
    engine: str
    hypotheses: int
    max_batch: int
    obstacles: bool
    occupancy: bool
    refine: int

    @property
    def fixed_batches(self) -> bool:
        """Whether validation batches are padded to fixed sizes: MJX (either backend) compiles once per batch
        size, while the C engine has nothing to compile per size that a new object does not recompile anyway."""
        return self.engine != "c"

    @property
    def vary_size(self) -> bool:
        """Whether object hypotheses vary the object's size: MJX runs every hypothesis on one compiled model, so
        only mass, friction and pose vary there."""
        return self.engine == "c"

    @property
    def jitter(self) -> bool:
        """Whether the neighbours shift per hypothesis (``obstacle_jitter``, C only: MJX runs every row on one
        model)."""
        return self.config.obstacle_jitter > 0 and self.engine == "c"


def resolve(config: PipelineConfig, table_z: float) -> FrameSettings:
    """``config`` resolved for a frame whose table lies at ``table_z`` metres (:class:`FrameSettings`)."""
    c = config.physics == "c"
    K = (6 if c else 1) if config.hypotheses is None else int(config.hypotheses)
    rollouts = (256 if c else 64) if config.max_rollouts is None else int(config.max_rollouts)
    obstacles = c if config.obstacles is None else bool(config.obstacles)
    tz = float(table_z)
    return FrameSettings(
        config=config, table_z=tz, grasp=dataclasses.replace(config.grasp, table_z=tz),
        bimanual=dataclasses.replace(config.bimanual, table_z=tz),
        validation=dataclasses.replace(config.validation, table_z=tz), engine=config.physics, hypotheses=K,
        max_batch=max(1, min(int(config.max_candidates), rollouts // K)), obstacles=obstacles,
        occupancy=obstacles if config.occupancy is None else bool(config.occupancy),
        refine=(8 if c and K > 1 else 0) if config.refine is None else int(config.refine))
