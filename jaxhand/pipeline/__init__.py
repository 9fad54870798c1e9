"""The seed's Figure 1 system as one call, :func:`run`: an RGB-D frame in, a validated and executed grasp of
the detected object out (:mod:`.runner` documents the stages).

Imports every lower room (kinematics, world, perception, planning, sim); only :mod:`jaxhand.app` imports it.
"""
from jaxhand.pipeline.runner import (STATUS_NO_GRASP, STATUS_NO_IK, STATUS_NO_TARGET, STATUS_NOTHING, STATUS_OK,
                                     STATUS_UNREACHABLE, PipelineConfig, PipelineResult, check_frame,
                                     choose_target, default_config, execute_grasp, grasp_candidates, listed,
                                     localize_detections, margin_choice, run, spared, verdict_margins)

__all__ = ["PipelineConfig", "default_config", "PipelineResult", "check_frame", "run", "execute_grasp",
           "grasp_candidates", "listed", "localize_detections", "choose_target", "STATUS_OK", "STATUS_NOTHING",
           "STATUS_NO_TARGET", "STATUS_UNREACHABLE", "STATUS_NO_IK", "STATUS_NO_GRASP", "verdict_margins",
           "margin_choice", "spared"]
