"""jaxhand: D-H kinematics of the paper's 21-DOF hand, batched IK, MuJoCo/MJX simulation, the robot pipeline.

Rooms, lowest first (each imports only the rooms before it; ``tests/test_layers.py`` checks it):

  kinematics   D-H chains, the paper's hand and its FK, batched IK, URDF export
  world        objects, camera geometry, the hand as MJCF, the rendered tabletop scene
  perception   box + depth -> object, unexplained depth, target choice, synthetic training data
  planning     grasp candidates, one-hand grasps, two-hand clamps (a peer of perception)
  sim          batched grasp validation on MJX and MuJoCo C, over object hypotheses, over devices
  pipeline     RGB-D frame -> detected, localized, planned, validated and executed grasp
  app          command line, demo, report, evaluation

The names below (``jaxhand.paper_hand``, ``jaxhand.GraspValidator``, ``jaxhand.pipeline``, ...) are imported on
first use, so ``import jaxhand.kinematics`` loads neither MuJoCo nor the simulator. May import jaxdet; jaxdet
never imports jaxhand. Angles in radians, lengths in metres, frames right-handed; a transform ``T_a_b`` maps
points in frame b to frame a.
"""

import importlib as _importlib
import os as _os

from jaxhand import _aliases

# MuJoCo picks its OpenGL backend when it is first imported (jaxhand.sim imports it): without a display the
# default (GLFW) cannot render, so headless machines get EGL unless the user chose a backend.
if "MUJOCO_GL" not in _os.environ and not _os.environ.get("DISPLAY"):
    _os.environ["MUJOCO_GL"] = "egl"

_aliases.install()

_ROOMS = ("kinematics", "world", "perception", "planning", "sim", "pipeline", "app")

# public name -> the module it lives in
_HOMES = {
    **{n: "jaxhand.kinematics" for n in ("DHChain", "dh_matrix", "FKResult", "HandModel", "TwoHandRig",
                                         "paper_hand", "two_hand_rig")},
    **{n: "jaxhand.world" for n in ("CLASSES", "ObjectSpec", "sample_object", "Intrinsics", "kinect_v2_intrinsics",
                                    "SceneConfig", "sample_scene", "hand_xml", "mounted_hand_xml")},
    "object_position_from_box": "jaxhand.perception.depth",
    **{n: "jaxhand.planning" for n in ("BimanualCandidates", "GraspCandidates", "plan_grasps", "BimanualConfig",
                                       "BimanualPlan", "plan_bimanual")},
    **{n: "jaxhand.sim" for n in ("GraspValidator", "RobustValidator", "ValidationConfig", "ValidationResult")},
    **{n: "jaxhand.sim.sharding" for n in ("solve_sharded", "validate_sharded")},
    **{n: "jaxhand.perception" for n in ("LocalizedObject", "unexplained_boxes")},
    **{n: "jaxhand.pipeline" for n in ("PipelineConfig", "PipelineResult", "choose_target", "margin_choice",
                                       "verdict_margins")},
}

__all__ = list(_ROOMS) + list(_HOMES)


def __getattr__(name: str):
    """``jaxhand.<name>``: a room, an old flat module path (:mod:`jaxhand._aliases`) or a public name, imported
    on first use."""
    if name in _ROOMS:
        value = _importlib.import_module(f"jaxhand.{name}")
    elif name in _aliases.MOVED:
        value = _importlib.import_module(f"jaxhand.{name}")
    elif name in _HOMES:
        value = getattr(_importlib.import_module(_HOMES[name]), name)
    else:
        raise AttributeError(f"module 'jaxhand' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__) | set(_aliases.MOVED))
