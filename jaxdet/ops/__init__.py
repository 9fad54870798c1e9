"""Jit-compiled detection primitives with torchvision semantics (boxes, anchors, NMS, soft-NMS, RoI ops,
the trunk's 2x2 max pool, a fused 3x3 conv for thin inputs, a ReLU whose gradient reads its output)."""
from jaxdet.ops.activations import relu
from jaxdet.ops.anchors import base_anchors, generate_anchors, num_anchors
from jaxdet.ops.boxes import BBOX_XFORM_CLIP, box_area, box_iou, clip_boxes, decode_boxes, encode_boxes
from jaxdet.ops.conv import conv3x3_kernel_applies, conv3x3_relu
from jaxdet.ops.nms import batched_nms, nms
from jaxdet.ops.pool import max_pool_2x2, relu_max_pool_2x2
from jaxdet.ops.roi import roi_align, roi_pool, roi_pool_max_bin
from jaxdet.ops.soft_nms import batched_soft_nms, soft_nms

__all__ = [
    "BBOX_XFORM_CLIP", "box_area", "box_iou", "clip_boxes", "encode_boxes", "decode_boxes",
    "base_anchors", "generate_anchors", "num_anchors",
    "relu", "conv3x3_relu", "conv3x3_kernel_applies", "nms", "batched_nms", "max_pool_2x2",
    "relu_max_pool_2x2", "soft_nms", "batched_soft_nms", "roi_pool", "roi_pool_max_bin", "roi_align",
]
