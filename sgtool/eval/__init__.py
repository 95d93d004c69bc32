"""Evaluation: trajectory, image, semantic (and reconstruction) metrics, and the run protocol."""

from sgtool.eval.image import depth_l1_cm, ms_ssim, psnr, ssim, ssim_map
from sgtool.eval.semantic import ConfusionMatrix, PerFrameMIoU, frame_miou
from sgtool.eval.trajectory import align_rigid, align_trajectory, ate, ate_errors, rpe

__all__ = [
    "ConfusionMatrix",
    "PerFrameMIoU",
    "align_rigid",
    "align_trajectory",
    "ate",
    "ate_errors",
    "depth_l1_cm",
    "frame_miou",
    "ms_ssim",
    "psnr",
    "rpe",
    "ssim",
    "ssim_map",
]
