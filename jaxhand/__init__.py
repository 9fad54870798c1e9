"""jaxhand: D-H kinematics of the paper's 21-DOF hand, batched IK, MuJoCo/MJX simulation, the robot pipeline.

May import jaxdet; jaxdet never imports jaxhand. Angles in radians, lengths in metres, frames right-handed;
a transform ``T_a_b`` maps points in frame b to frame a.
"""

import os as _os

# MuJoCo picks its OpenGL backend when it is first imported (jaxhand.sim imports it): without a display the
# default (GLFW) cannot render, so headless machines get EGL unless the user chose a backend.
if "MUJOCO_GL" not in _os.environ and not _os.environ.get("DISPLAY"):
    _os.environ["MUJOCO_GL"] = "egl"

__all__: list[str] = []

# D-H kinematics and the paper's hand (helper B)
from jaxhand.dh import DHChain, dh_matrix  # noqa: E402
from jaxhand.hand import FKResult, HandModel, TwoHandRig, paper_hand, two_hand_rig  # noqa: E402

from jaxhand import ik, urdf  # noqa: E402,F401  (submodules: jaxhand.ik.solve, jaxhand.urdf.hand_urdf)

__all__ += ["DHChain", "dh_matrix", "FKResult", "HandModel", "TwoHandRig", "paper_hand", "two_hand_rig"]

# objects / scene / camera / dataset (helper G)
from jaxhand.objects import CLASSES, ObjectSpec, sample_object  # noqa: E402
from jaxhand.camera import Intrinsics, kinect_v2_intrinsics, object_position_from_box  # noqa: E402
from jaxhand.scene import SceneConfig, sample_scene  # noqa: E402

__all__ += ["CLASSES", "ObjectSpec", "sample_object", "Intrinsics", "kinect_v2_intrinsics",
            "object_position_from_box", "SceneConfig", "sample_scene"]

# the hand as MJCF (helper D)
from jaxhand.mjcf import hand_xml, mounted_hand_xml  # noqa: E402

__all__ += ["hand_xml", "mounted_hand_xml"]

# batched grasp validation (MJX + MuJoCo C) and grasp candidates (helper D)
from jaxhand.sim import (BimanualCandidates, GraspCandidates, GraspValidator, RobustValidator,  # noqa: E402
                         ValidationConfig, ValidationResult)
from jaxhand.grasp import plan_grasps  # noqa: E402
from jaxhand.bimanual import BimanualConfig, BimanualPlan, plan_bimanual  # noqa: E402  (both hands at once)
# over the devices of a mesh (jax.sharding)
from jaxhand.sharding import solve_sharded, validate_sharded  # noqa: E402

__all__ += ["BimanualCandidates", "GraspCandidates", "GraspValidator", "RobustValidator", "ValidationConfig",
            "ValidationResult", "plan_grasps", "BimanualConfig", "BimanualPlan", "plan_bimanual", "solve_sharded",
            "validate_sharded"]

# perception -> grasp: localization, the end-to-end pipeline, reports, the demo
from jaxhand.localize import LocalizedObject  # noqa: E402  (the function stays jaxhand.localize.localize)
from jaxhand.pipeline import (PipelineConfig, PipelineResult, choose_target, margin_choice,  # noqa: E402
                              verdict_margins)
from jaxhand import pipeline  # noqa: E402,F401  (jaxhand.pipeline.run)
from jaxhand.occupancy import unexplained_boxes  # noqa: E402

__all__ += ["LocalizedObject", "PipelineConfig", "PipelineResult", "choose_target", "margin_choice", "verdict_margins",
            "pipeline", "unexplained_boxes"]
