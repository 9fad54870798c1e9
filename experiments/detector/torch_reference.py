"""torchvision's Faster R-CNN configured as jaxdet's ``vgg16_c4c5_2fc`` benchmarks compare against.

FasterRCNN with vgg16().features[:-1] (conv5_3, stride 16), AnchorGenerator((128,256,512) x (0.5,1,2)), RoIPool
7x7 (torchvision.ops.roi_pool, max), a 4096-4096 head with dropout 0.5, pre-NMS 12000/6000, NMS 0.7, post-NMS
2000/1000, 256 anchors and 128 RoIs sampled per image, score threshold 0.001, 100 detections, hard NMS 0.5
(torchvision has no soft-NMS). Random weights; the class predictor set to a fixed, input-independent
distribution (background and 3 classes at 0.25 each, the rest ~1e-5) so that post-processing sees a realistic
load (3 candidate boxes per RoI above 0.001), as jaxdet's side of each benchmark does with ``class_bias``.
"""
from __future__ import annotations

import numpy as np


def class_bias(k: int) -> np.ndarray:
    """[k + 1] logits: background and 3 classes at 0, the rest at -10 (softmax 0.25 each / ~1e-5)."""
    b = np.full(k + 1, -10.0, np.float32)
    b[:4] = 0.0
    return b


def vgg16_faster_rcnn(num_classes: int, min_size: int, max_size: int, device):
    """The reference model on ``device`` (torch.device), its predictor biased by :func:`class_bias`."""
    import torch
    import torchvision
    from torch import nn
    from torchvision.models.detection import FasterRCNN
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor
    from torchvision.models.detection.rpn import AnchorGenerator
    from torchvision.ops import MultiScaleRoIAlign, roi_pool

    class Backbone(nn.Module):
        def __init__(self):
            super().__init__()
            self.body = torchvision.models.vgg16().features[:-1]  # through conv5_3 + ReLU, stride 16
            self.out_channels = 512

        def forward(self, x):
            return self.body(x)

    class Pool(MultiScaleRoIAlign):  # FasterRCNN insists on this type; forward is RoIPool 7x7 (max)
        def __init__(self):
            super().__init__(["0"], 7, 2)

        def forward(self, features, proposals, image_shapes):
            return roi_pool(features["0"], proposals, (7, 7), 1.0 / 16)

    head = nn.Sequential(nn.Flatten(), nn.Linear(512 * 49, 4096), nn.ReLU(True), nn.Dropout(0.5),
                         nn.Linear(4096, 4096), nn.ReLU(True), nn.Dropout(0.5))
    model = FasterRCNN(
        Backbone(), num_classes=None, min_size=min_size, max_size=max_size,  # None: the predictor sets K+1
        rpn_anchor_generator=AnchorGenerator(((128, 256, 512),), ((0.5, 1.0, 2.0),)),
        box_roi_pool=Pool(), box_head=head, box_predictor=FastRCNNPredictor(4096, num_classes + 1),
        rpn_pre_nms_top_n_train=12000, rpn_pre_nms_top_n_test=6000, rpn_post_nms_top_n_train=2000,
        rpn_post_nms_top_n_test=1000, rpn_nms_thresh=0.7, rpn_batch_size_per_image=256,
        box_batch_size_per_image=128, box_score_thresh=0.001, box_nms_thresh=0.5, box_detections_per_img=100,
    ).to(device)
    with torch.no_grad():
        model.roi_heads.box_predictor.cls_score.weight.zero_()
        model.roi_heads.box_predictor.cls_score.bias.copy_(torch.from_numpy(class_bias(num_classes)))
    return model
