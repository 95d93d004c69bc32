"""Metric definitions shared by SLAM (``metrics.json``) and ``sgtool eval``: a leaf package.

- :mod:`sgtool.metrics.trajectory`: rigid alignment, ATE, RPE;
- :mod:`sgtool.metrics.image`: PSNR, SSIM, MS-SSIM, LPIPS, depth L1;
- :mod:`sgtool.metrics.semantic`: confusion matrix, mIoU;
- :mod:`sgtool.metrics.figures`: the shared drawings (trajectory top view, metric labels).

It imports neither :mod:`sgtool.slam` nor :mod:`sgtool.eval` (tests/test_layering.py checks).
docs/metrics.md defines every number.
"""

from sgtool.metrics.image import depth_l1_cm, ms_ssim, psnr, ssim, ssim_map
from sgtool.metrics.semantic import ConfusionMatrix, PerFrameMIoU, frame_miou
from sgtool.metrics.trajectory import align_rigid, align_trajectory, ate, ate_errors, rpe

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
