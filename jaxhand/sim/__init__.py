"""Batched grasp validation in MuJoCo: every candidate simulated through approach, close, lift, hold and a
six-direction disturbance, on MJX or MuJoCo's C engine, with one verdict (:mod:`.validator`); the same over K
object hypotheses at once (:mod:`.robust`); over the devices of a mesh (:mod:`.sharding`).

Imports :mod:`jaxhand.kinematics`, :mod:`jaxhand.world` and :mod:`jaxhand.planning` (for the candidate types).
"""
from jaxhand.planning.candidates import BimanualCandidates, GraspCandidates
from jaxhand.sim.robust import RobustValidator
from jaxhand.sim.validator import (HAND_PREFIXES, OBJECT_CONAFFINITY, OBJECT_CONTYPE, OBSTACLE_CONAFFINITY,
                                   OBSTACLE_CONTYPE, STATIC_CONAFFINITY, STATIC_CONTYPE, GraspValidator,
                                   ValidationConfig, ValidationResult, agreement, default_config, fast_config,
                                   validation_xml)

__all__ = ["ValidationConfig", "default_config", "fast_config", "GraspCandidates", "BimanualCandidates",
           "ValidationResult", "GraspValidator", "RobustValidator", "validation_xml", "agreement",
           "HAND_PREFIXES", "OBJECT_CONTYPE", "OBJECT_CONAFFINITY", "OBSTACLE_CONTYPE", "OBSTACLE_CONAFFINITY",
           "STATIC_CONTYPE", "STATIC_CONAFFINITY"]
