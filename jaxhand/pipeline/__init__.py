"""The seed's Figure 1 system as one call, :func:`run`: an RGB-D frame in, a validated and executed grasp of
the detected object out, as a chain of named stages (:mod:`.stages`: perceive, plan, validate, select, refine,
execute) over typed inputs and outputs.

  config       PipelineConfig, the statuses, the settings resolved once per frame (FrameSettings)
  checks       what enters (a rigid camera pose, depth in metres, the table below the camera) and whether the
               perceived scene is possible
  stages       the stages and their dataclasses
  scene_model  what the validation simulates around the target (hypotheses, padded neighbours, static boxes)
  selection    margins to the success bounds, neighbours spared, the choice over hypotheses
  execute      the chosen grasp run once more and rendered
  result       PipelineResult and the chosen grasp's record
  runner       run

Imports every lower room (kinematics, world, perception, planning, sim); only :mod:`jaxhand.app` imports it.
"""
from jaxhand.perception.targets import choose_target, listed, localize_detections
from jaxhand.pipeline.checks import check_depth_units, check_pose, check_table_z
from jaxhand.pipeline.config import (STATUS_IMPOSSIBLE, STATUS_NO_GRASP, STATUS_NO_IK, STATUS_NO_TARGET, STATUS_NOTHING,
                                     STATUS_OK, STATUS_UNREACHABLE, FrameSettings, PipelineConfig, default_config,
                                     resolve)
from jaxhand.pipeline.execute import execute_grasp
from jaxhand.pipeline.result import PipelineResult, grasp_candidates
from jaxhand.pipeline.runner import run
from jaxhand.pipeline.selection import margin_choice, spared, verdict_margins
from jaxhand.pipeline.stages import check_frame

__all__ = ["PipelineConfig", "default_config", "FrameSettings", "resolve", "PipelineResult", "check_frame", "run",
           "execute_grasp", "grasp_candidates", "listed", "localize_detections", "choose_target", "STATUS_OK",
           "STATUS_NOTHING", "STATUS_NO_TARGET", "STATUS_UNREACHABLE", "STATUS_NO_IK", "STATUS_NO_GRASP",
           "STATUS_IMPOSSIBLE", "check_pose", "check_depth_units", "check_table_z",
           "verdict_margins", "margin_choice", "spared"]
