"""Kinematics of the hand: D-H chains (:mod:`.dh`), the paper's 21-DOF hand and its forward kinematics
(:mod:`.hand`), batched inverse kinematics (:mod:`.ik`) and URDF export (:mod:`.urdf`).

The lowest room of jaxhand: it imports nothing else of jaxhand.
"""
from jaxhand.kinematics.dh import DHChain, dh_matrix
from jaxhand.kinematics.hand import FKResult, HandModel, TwoHandRig, paper_hand, two_hand_rig
from jaxhand.kinematics import ik, urdf  # noqa: F401

__all__ = ["DHChain", "dh_matrix", "FKResult", "HandModel", "TwoHandRig", "paper_hand", "two_hand_rig", "ik",
           "urdf"]
