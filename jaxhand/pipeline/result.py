"""What a pipeline run returns (:class:`PipelineResult`), and the chosen grasp's record to and from candidates."""
from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from jaxhand.pipeline.config import STATUS_OK
from jaxhand.planning.candidates import BimanualCandidates, GraspCandidates

__all__ = ["PipelineResult", "GRASP_KEYS", "grasp_fields", "grasp_candidates"]


@dataclasses.dataclass
class PipelineResult:
    """What the pipeline saw and did (everything JSON-serialisable through :meth:`to_dict`).

    Attributes:
      status: "ok", "nothing_detected", "target_absent", "impossible_geometry", "out_of_reach", "no_ik_solution"
        or "no_valid_grasp"; message: why.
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
        """True only when the run ended "ok" and the executed grasp held its object (``execution["success"]``,
        the simulator's verdict); any other status, "impossible_geometry" among them, is never a success."""
        return self.status == STATUS_OK and bool(self.execution and self.execution.get("success"))

    def to_dict(self) -> dict:
        return {"status": self.status, "message": self.message, "success": self.success,
                "detections": self.detections, "target": self.target, "candidates": self.candidates,
                "grasp": self.grasp, "execution": self.execution, "timings": self.timings,
                "occupancy": self.occupancy}


GRASP_KEYS = (("wrist_pos", "wrist_pos"), ("wrist_quat", "wrist_quat"), ("approach_dir", "approach"),
               ("q_pre", "q_pre"), ("q_close", "q_close"))


def grasp_fields(c1) -> dict:
    """A chosen candidate ``[1]``'s wrist pose and joint targets as lists (``[right, left]`` pairs of a two-hand
    candidate), keyed as in ``PipelineResult.grasp``."""
    parts = c1.hands() if isinstance(c1, BimanualCandidates) else (c1,)
    out = {k: [np.asarray(getattr(p, f)[0]).tolist() for p in parts] for k, f in GRASP_KEYS}
    return {k: v[0] for k, v in out.items()} if len(parts) == 1 else out


def grasp_candidates(grasp: dict):
    """The candidate ``[1]`` of a ``PipelineResult.grasp`` record (from its JSON form too), to execute again:
    :class:`jaxhand.planning.GraspCandidates`, or :class:`jaxhand.planning.BimanualCandidates` when ``hand`` is "both"."""
    def one(h=None):
        return GraspCandidates(*(np.asarray(grasp[k] if h is None else grasp[k][h], np.float32)[None]
                                      for k, _ in GRASP_KEYS))
    return BimanualCandidates(one(0), one(1)) if grasp.get("hand") == "both" else one()
