"""jaxhand: D-H kinematics of the paper's 21-DOF hand, batched IK, MuJoCo/MJX simulation, the robot pipeline.

May import jaxdet; jaxdet never imports jaxhand. Angles in radians, lengths in metres, frames right-handed;
a transform ``T_a_b`` maps points in frame b to frame a.
"""

__all__: list[str] = []

# objects / scene / camera / dataset (helper G)
from jaxhand.objects import CLASSES, ObjectSpec, sample_object  # noqa: E402

__all__ += ["CLASSES", "ObjectSpec", "sample_object"]
