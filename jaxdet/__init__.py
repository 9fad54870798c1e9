"""jaxdet: Faster R-CNN (VGG16, conv4_3 + conv5_3 fusion, soft-NMS) in JAX/Flax nnx.

Knows nothing of robots. Conventions: boxes ``[N, 4]`` float32 xyxy in pixels (no +1), images NHWC,
fixed shapes with validity masks or counts, outputs padded with -1 (indices) and 0 (values).
"""
from jaxdet import ops  # noqa: F401
from jaxdet.config import ImplConfig, ModelConfig, default_config, get_preset, presets  # noqa: F401
from jaxdet.models.faster_rcnn import FasterRCNN, build, cast_for_inference  # noqa: F401
from jaxdet.checkpoint import load_model, save_model  # noqa: F401
from jaxdet.detector import Detector  # noqa: F401
from jaxdet.visualize import draw_detections  # noqa: F401
from jaxdet import evaluate, losses, targets  # noqa: F401,E402
from jaxdet.data.coco import load_coco  # noqa: F401,E402
from jaxdet.data.voc import load_voc  # noqa: F401,E402
from jaxdet import train  # noqa: F401,E402  (the module: jaxdet.train.train(cfg, dataset, workdir))
from jaxdet.train import TrainingDiverged  # noqa: F401,E402
from jaxdet.train_config import TrainConfig  # noqa: F401,E402

__all__ = ["ops", "ImplConfig", "ModelConfig", "default_config", "get_preset", "presets", "FasterRCNN", "build",
           "cast_for_inference", "load_model", "save_model", "Detector", "draw_detections"]
__all__ += ["evaluate", "losses", "targets", "load_coco", "load_voc", "TrainConfig", "train", "TrainingDiverged"]
