"""A :class:`~sgtool.data.types.Frame` as torch tensors on a device: what SLAM and eval consume.

The frame is already at the SLAM resolution (the sequence was opened with the run's
``downscale`` / ``crop``, :mod:`sgtool.data.base`); :func:`prepare_frame` only converts it and
applies the run's depth cut. It never resizes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from sgtool.data.types import Frame


@dataclass
class SlamFrame:
    """One frame prepared for SLAM. H, W: the SLAM resolution."""

    index: int  # position in the processed (start/stride-selected) frame list
    timestamp: float
    rgb: Tensor  # [H, W, 3] float32 [0, 1]
    depth: Tensor  # [H, W] float32 metres, 0 = invalid
    labels: Tensor | None  # [H, W] int64, -1 = ignore
    gt_c2w: np.ndarray | None  # [4, 4] float64
    eval_labels: Tensor | None = None  # [H, W] exact labels when ``labels`` are noisy input

    @property
    def truth_labels(self) -> Tensor | None:
        """What metrics score against: ``eval_labels`` when present, else ``labels``."""
        return self.eval_labels if self.eval_labels is not None else self.labels

    @property
    def valid_fraction(self) -> float:
        return float((self.depth > 0).float().mean())


def prepare_frame(
    frame: Frame, index: int, device: torch.device | str, depth_max_m: float = 0.0
) -> SlamFrame:
    """numpy -> tensors on ``device``, with non-finite / negative depth and depth beyond
    ``depth_max_m`` (> 0; 0 = no limit) set to 0 (invalid) and colour clamped to [0, 1].

    Args:
        frame: a frame of a sequence opened at the SLAM resolution.
        index: the processed-frame index recorded in the result.
        device: where the tensors go.
        depth_max_m: depth cut in metres (``data.depth_max_m``).
    """
    device = torch.device(device)
    rgb = np.asarray(frame.rgb, dtype=np.float32)
    depth = np.nan_to_num(np.asarray(frame.depth_m, dtype=np.float32), nan=0.0, posinf=0.0)
    depth[depth < 0] = 0.0
    if depth_max_m > 0:
        depth[depth > depth_max_m] = 0.0
    return SlamFrame(
        index=index,
        timestamp=float(frame.timestamp),
        rgb=torch.from_numpy(np.ascontiguousarray(rgb)).clamp(0, 1).to(device),
        depth=torch.from_numpy(np.ascontiguousarray(depth)).to(device),
        labels=_label_tensor(frame.labels, device),
        gt_c2w=None if frame.c2w is None else np.asarray(frame.c2w, dtype=np.float64),
        eval_labels=_label_tensor(frame.eval_labels, device),
    )


def _label_tensor(labels: np.ndarray | None, device: torch.device) -> Tensor | None:
    if labels is None:
        return None
    return torch.from_numpy(np.ascontiguousarray(labels).astype(np.int64)).to(device)
