"""Grasp candidates (:mod:`.candidates`) and how they are planned: one hand's top and side grasps with
pre-shapes and IK-solved joint targets (:mod:`.grasp`), both hands' two-palm clamps (:mod:`.bimanual`).

Imports :mod:`jaxhand.kinematics` and :mod:`jaxhand.world`, never perception or simulation: the candidate types
live here, in the lower room, and the simulator consumes them.
"""
from jaxhand.planning import bimanual, candidates, grasp  # noqa: F401
from jaxhand.planning.bimanual import BimanualConfig, BimanualPlan, plan_bimanual
from jaxhand.planning.candidates import BimanualCandidates, GraspCandidates
from jaxhand.planning.grasp import GraspConfig, GraspPlan, plan_grasps

__all__ = ["bimanual", "candidates", "grasp", "BimanualConfig", "BimanualPlan", "plan_bimanual",
           "BimanualCandidates", "GraspCandidates", "GraspConfig", "GraspPlan", "plan_grasps"]
