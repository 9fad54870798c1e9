"""jaxdet: Faster R-CNN (VGG16, conv4_3 + conv5_3 fusion, soft-NMS) in JAX/Flax nnx.

Knows nothing of robots. Conventions: boxes ``[N, 4]`` float32 xyxy in pixels (no +1), images NHWC,
fixed shapes with validity masks or counts, outputs padded with -1 (indices) and 0 (values).
"""
from jaxdet import ops  # noqa: F401

__all__ = ["ops"]
