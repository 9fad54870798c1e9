"""From an RGB-D frame and detection boxes to objects: the depth in a box gives an object's centre and top
(:mod:`.depth`), with its class its yaw and size (:mod:`.localize`); depth no perceived object explains becomes
static boxes (:mod:`.occupancy`); :mod:`.dataset` renders the synthetic training data the detector learns from.

Imports :mod:`jaxhand.kinematics` and :mod:`jaxhand.world`, never planning or simulation.
"""
from jaxhand.perception import dataset, depth, localize, occupancy  # noqa: F401
from jaxhand.perception.localize import LocalizedObject
from jaxhand.perception.occupancy import unexplained_boxes

__all__ = ["dataset", "depth", "localize", "occupancy", "LocalizedObject", "unexplained_boxes"]
