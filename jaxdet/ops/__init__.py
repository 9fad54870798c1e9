"""Jit-compiled detection primitives with torchvision semantics (boxes, anchors, NMS, soft-NMS, RoI ops)."""
