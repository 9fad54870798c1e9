"""URDF export of a ``HandModel`` (or a two-hand rig) so ROS tools and pytorch_kinematics can load the same hand.

Each D-H link ``A_i(q) = pre_i Rot_z(q_i) post_i`` (``DHChain.split_transforms``) becomes a revolute URDF joint
about its local z axis placed at ``post_{i-1} @ pre_i`` in the parent link; the fixed palm and fingertip frames
become fixed joints (``HandModel.body_tree``). Link names: ``base``, ``wrist_link``, ``palm``,
``{finger}_link{0..3}``, ``{finger}_tip``; joint names are ``hand.joint_names`` (``wrist``, ``thumb_base`` ...),
plus fixed joints ``palm_fixed`` and ``{finger}_tip_fixed``. Lengths metres, angles radians; URDF ``rpy`` is
fixed-axis roll-pitch-yaw, ``R = Rz(yaw) Ry(pitch) Rx(roll)``.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np

from jaxhand.kinematics.hand import HandModel, TwoHandRig

__all__ = ["hand_urdf", "rig_urdf", "matrix_to_rpy"]


def matrix_to_rpy(R) -> tuple[float, float, float]:
    """Rotation matrix ``[3, 3]`` -> URDF ``(roll, pitch, yaw)`` with ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    R = np.asarray(R, np.float64)
    sp = -R[2, 0]
    pitch = math.asin(max(-1.0, min(1.0, sp)))
    if abs(R[2, 0]) < 1.0 - 1e-12:
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    else:                      # gimbal lock: put everything in roll
        yaw = 0.0
        roll = math.atan2(-R[1, 2], R[1, 1])
    return roll, pitch, yaw


def _fmt(v) -> str:
    return " ".join(f"{float(x):.12g}" for x in v)


def _origin(parent_el, T):
    ET.SubElement(parent_el, "origin", xyz=_fmt(np.asarray(T)[:3, 3]), rpy=_fmt(matrix_to_rpy(np.asarray(T)[:3, :3])))


def _add_link(robot, name, seg_len=0.0, radius=0.008):
    link = ET.SubElement(robot, "link", name=name)
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "origin", xyz=_fmt([seg_len / 2, 0, 0]), rpy="0 0 0")
    ET.SubElement(inertial, "mass", value="0.01")
    ET.SubElement(inertial, "inertia", ixx="1e-6", ixy="0", ixz="0", iyy="1e-6", iyz="0", izz="1e-6")
    if seg_len > 0:
        # The D-H link runs along local x (Trans_x(a)); a cylinder rotated onto x shows it in viewers.
        vis = ET.SubElement(link, "visual")
        ET.SubElement(vis, "origin", xyz=_fmt([seg_len / 2, 0, 0]), rpy=_fmt([0, math.pi / 2, 0]))
        geom = ET.SubElement(vis, "geometry")
        ET.SubElement(geom, "cylinder", radius=f"{radius}", length=f"{seg_len:.12g}")
    return link


def _emit_tree(robot, tree, hand: HandModel, prefix: str, root_parent: str | None):
    a = np.asarray(hand.fingers.a, np.float64)
    for b in tree:
        name = b["name"]
        seg = 0.0
        for f, fname in enumerate(hand.finger_names):
            for k in range(4):
                if name == f"{prefix}{fname}_link{k}":
                    seg = float(a[f, k])
        if b["parent"] is None:
            _add_link(robot, name)
            if root_parent is not None:
                j = ET.SubElement(robot, "joint", name=f"{name}_mount", type="fixed")
                ET.SubElement(j, "parent", link=root_parent)
                ET.SubElement(j, "child", link=name)
                _origin(j, b["T"])
            continue
        _add_link(robot, name, seg)
        if b["joint"] is not None:
            j = ET.SubElement(robot, "joint", name=b["joint"], type="revolute")
            ET.SubElement(j, "parent", link=b["parent"])
            ET.SubElement(j, "child", link=name)
            _origin(j, b["T"])
            ET.SubElement(j, "axis", xyz=_fmt(b["axis"]))
            lo, hi = b["range"]
            ET.SubElement(j, "limit", lower=f"{lo:.12g}", upper=f"{hi:.12g}", effort="1.0", velocity="3.0")
        else:
            fixed_name = name.replace("_tip", "_tip_fixed") if name.endswith("_tip") else f"{name}_fixed"
            j = ET.SubElement(robot, "joint", name=fixed_name, type="fixed")
            ET.SubElement(j, "parent", link=b["parent"])
            ET.SubElement(j, "child", link=name)
            _origin(j, b["T"])


def hand_urdf(hand: HandModel, name: str = "paper_hand") -> str:
    """URDF XML string of ``hand``.

    The root link is ``base`` (the hand base frame); a non-identity ``hand.mount`` adds a ``world`` root link and
    a fixed joint ``base_mount`` (world <- base). Joint zero = D-H zero pose; limits from ``hand.lower/upper``.

    Raises:
      TypeError: ``hand`` is not a ``HandModel``.
    """
    if not isinstance(hand, HandModel):
        raise TypeError(f"hand must be a HandModel, got {type(hand).__name__}")
    robot = ET.Element("robot", name=name)
    tree = hand.body_tree()
    mount = np.asarray(hand.mount, np.float64)
    if np.allclose(mount, np.eye(4)):
        tree[0] = dict(tree[0], T=np.eye(4))
        _emit_tree(robot, tree, hand, "", None)
    else:
        _add_link(robot, "world")
        _emit_tree(robot, tree, hand, "", "world")
    ET.indent(robot)
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def rig_urdf(rig: TwoHandRig, name: str = "two_hands") -> str:
    """URDF of both hands under one ``world`` link; every link/joint name is prefixed ``right_`` or ``left_``.

    Raises:
      TypeError: ``rig`` is not a ``TwoHandRig``.
    """
    if not isinstance(rig, TwoHandRig):
        raise TypeError(f"rig must be a TwoHandRig, got {type(rig).__name__}")
    robot = ET.Element("robot", name=name)
    _add_link(robot, "world")
    for hand in rig.hands:
        p = f"{hand.side}_"
        tree = hand.body_tree(prefix=p)
        for b in tree:
            if b["joint"] is not None and not b["joint"].startswith(p):
                b["joint"] = p + b["joint"]
        _emit_tree(robot, tree, hand, p, "world")
    ET.indent(robot)
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"
