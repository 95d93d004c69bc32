"""2D segmentation front-ends (DINOv2 + the paper's head, a small RGB-D U-Net) and their file."""

from sgtool.semantics.models.heads import DinoV2Head, SegModel, UNetSeg, build_model
from sgtool.semantics.models.model_file import load_backbone_weights, load_model, save_model
from sgtool.semantics.models.vit import DinoV2

__all__ = [
    "DinoV2",
    "DinoV2Head",
    "SegModel",
    "UNetSeg",
    "build_model",
    "load_backbone_weights",
    "load_model",
    "save_model",
]
