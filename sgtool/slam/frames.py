"""Frames at the SLAM resolution, as tensors on the SLAM device."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from sgtool.config import DataConfig
from sgtool.data.types import Frame
from sgtool.geometry.camera import Camera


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


def slam_camera(camera: Camera, cfg: DataConfig) -> Camera:
    """Intrinsics at the SLAM resolution: source camera scaled by ``downscale``, then cropped."""
    cam = camera if cfg.downscale == 1.0 else camera.scaled(cfg.downscale)
    return cam.cropped(cfg.crop)


#: a block whose valid depths spread more than this fraction of their mean is a depth edge
EDGE_SPREAD = 0.05


def _centre_maps(src_hw: tuple[int, int], size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Source coordinates of the destination pixel centres (centre-at-integer convention)."""
    (h, w), (dw, dh) = src_hw, size
    xs = (np.arange(dw, dtype=np.float32) + 0.5) * (w / dw) - 0.5
    ys = (np.arange(dh, dtype=np.float32) + 0.5) * (h / dh) - 0.5
    mx, my = np.meshgrid(xs, ys)
    return mx, my


def _nearest_centre(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize sampling at the destination pixel centres (cv2's INTER_NEAREST
    picks the top-left source pixel instead, shifting the image by half a block)."""
    mx, my = _centre_maps(img.shape[:2], size)
    xi = np.clip(np.floor(mx + 0.5).astype(np.int64), 0, img.shape[1] - 1)
    yi = np.clip(np.floor(my + 0.5).astype(np.int64), 0, img.shape[0] - 1)
    return img[yi, xi]


def downscale_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """[H, W] metres -> size (w, h). Integer factors: mean of each block's valid depths, 0 where
    the block is mostly invalid or spans a depth edge (no flying pixels); other factors:
    nearest sample at the destination pixel centre."""
    h, w = depth.shape
    dw, dh = size
    if h % dh == 0 and w % dw == 0 and h // dh == w // dw:
        k = h // dh
        blocks = depth.reshape(dh, k, dw, k).transpose(0, 2, 1, 3).reshape(dh, dw, k * k)
        valid = blocks > 0
        n = valid.sum(-1)
        mean = np.where(n > 0, blocks.sum(-1) / np.maximum(n, 1), 0.0)
        hi = np.where(valid, blocks, -np.inf).max(-1)
        lo = np.where(valid, blocks, np.inf).min(-1)
        ok = (n * 2 > k * k) & (hi - lo <= EDGE_SPREAD * np.maximum(mean, 1e-6))
        return np.where(ok, mean, 0.0).astype(np.float32)
    return _nearest_centre(depth, size)


def prepare_frame(
    frame: Frame, index: int, source_camera: Camera, cfg: DataConfig, device: torch.device
) -> SlamFrame:
    """Resize (area for colour, nearest for depth and labels), crop, sanitise depth."""
    cam = source_camera if cfg.downscale == 1.0 else source_camera.scaled(cfg.downscale)
    size = (cam.width, cam.height)
    rgb = np.asarray(frame.rgb, dtype=np.float32)
    depth = np.nan_to_num(np.asarray(frame.depth_m, dtype=np.float32), nan=0.0, posinf=0.0)
    depth[depth < 0] = 0.0
    labels, eval_labels = frame.labels, frame.eval_labels
    if (rgb.shape[1], rgb.shape[0]) != size:
        rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        depth = downscale_depth(depth, size)
        if labels is not None:
            labels = _nearest_centre(labels.astype(np.int32), size)
        if eval_labels is not None:
            eval_labels = _nearest_centre(eval_labels.astype(np.int32), size)
    if cfg.depth_max_m > 0:
        depth[depth > cfg.depth_max_m] = 0.0
    e = cfg.crop
    if e:
        rgb, depth = rgb[e:-e, e:-e], depth[e:-e, e:-e]
        labels = labels[e:-e, e:-e] if labels is not None else None
        eval_labels = eval_labels[e:-e, e:-e] if eval_labels is not None else None
    return SlamFrame(
        index=index,
        timestamp=float(frame.timestamp),
        rgb=torch.from_numpy(np.ascontiguousarray(rgb)).clamp(0, 1).to(device),
        depth=torch.from_numpy(np.ascontiguousarray(depth)).to(device),
        labels=_label_tensor(labels, device),
        gt_c2w=None if frame.c2w is None else np.asarray(frame.c2w, dtype=np.float64),
        eval_labels=_label_tensor(eval_labels, device),
    )


def _label_tensor(labels: np.ndarray | None, device: torch.device) -> Tensor | None:
    if labels is None:
        return None
    return torch.from_numpy(np.ascontiguousarray(labels).astype(np.int64)).to(device)
