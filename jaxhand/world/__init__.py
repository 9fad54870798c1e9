"""The simulated world: objects on the table (:mod:`.objects`), pinhole RGB-D camera geometry (:mod:`.camera`),
the hand as MJCF (:mod:`.mjcf`), the rendered tabletop scene (:mod:`.scene`; its looks' ranges in
:mod:`.randomization`, shapes of no class in :mod:`.distractors`) and the RGB-D sensor that reports it
(:mod:`.sensor`: ideal or Kinect v2).

Imports only :mod:`jaxhand.kinematics` of jaxhand.
"""
from jaxhand.world import camera, mjcf, objects, scene, sensor  # noqa: F401
from jaxhand.world.camera import Intrinsics, kinect_v2_intrinsics
from jaxhand.world.mjcf import hand_xml, mounted_hand_xml
from jaxhand.world.objects import CLASSES, ObjectSpec, sample_object
from jaxhand.world.scene import SceneConfig, sample_scene

__all__ = ["camera", "mjcf", "objects", "scene", "sensor", "Intrinsics", "kinect_v2_intrinsics", "hand_xml",
           "mounted_hand_xml", "CLASSES", "ObjectSpec", "sample_object", "SceneConfig", "sample_scene"]
