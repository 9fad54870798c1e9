"""Batched grasp validation in MuJoCo: every candidate simulated through approach, close, lift, hold and a
six-direction disturbance, on MJX or MuJoCo's C engine, with one verdict.

  config     ValidationConfig: schedule, success thresholds, solver options; the engines' names
  model      the validation scene as MJCF, compiled, its qpos / ctrl / sensor layout looked up by name
  schedule   the controls of the schedule, pure functions of the layout, the config and a candidate
  engines    MJXEngine and CEngine behind one interface: candidates -> checkpoint records
  verdict    records -> ValidationResult (the success criteria)
  validator  GraspValidator: the pieces together, for one object
  robust     RobustValidator: candidates x object hypotheses in one batched call
  sharding   validation (and IK) over the devices of a mesh

Imports :mod:`jaxhand.kinematics`, :mod:`jaxhand.world` and :mod:`jaxhand.planning` (for the candidate types).
"""
from jaxhand.planning.candidates import BimanualCandidates, GraspCandidates
from jaxhand.sim.config import ENGINES, ValidationConfig, default_config, fast_config
from jaxhand.sim.model import (HAND_PREFIXES, OBJECT_CONAFFINITY, OBJECT_CONTYPE, OBSTACLE_CONAFFINITY,
                               OBSTACLE_CONTYPE, STATIC_CONAFFINITY, STATIC_CONTYPE, validation_spec, validation_xml)
from jaxhand.sim.robust import RobustValidator
from jaxhand.sim.validator import GraspValidator
from jaxhand.sim.verdict import ValidationResult, agreement

__all__ = ["ValidationConfig", "default_config", "fast_config", "ENGINES", "GraspCandidates", "BimanualCandidates",
           "ValidationResult", "GraspValidator", "RobustValidator", "validation_spec", "validation_xml", "agreement",
           "HAND_PREFIXES", "OBJECT_CONTYPE", "OBJECT_CONAFFINITY", "OBSTACLE_CONTYPE", "OBSTACLE_CONAFFINITY",
           "STATIC_CONTYPE", "STATIC_CONAFFINITY"]
