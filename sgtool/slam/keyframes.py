"""Keyframes and the overlap-based choice of the mapping window.

A :class:`Keyframe` keeps what mapping (and bundle adjustment) needs of a frame, as tensors on
the SLAM device at the SLAM resolution. ``c2w`` is the current pose estimate; bundle adjustment
updates it with :meth:`Keyframe.set_c2w` (or plain assignment ``kf.c2w = new``), and the
pipeline copies keyframe poses back into the trajectory after every BA call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from sgtool.geometry.camera import Camera
from sgtool.map.init import backproject_pixels


@dataclass
class Keyframe:
    frame_index: int  # index into the processed (start/stride-selected) sequence
    c2w: Tensor  # [4, 4] float32 current camera-to-world estimate
    rgb: Tensor  # [H, W, 3]
    depth: Tensor  # [H, W] metres, 0 = invalid
    labels: Tensor | None  # [H, W] int64, -1 = ignore; None without semantics
    feature_target: Tensor  # [H, W, F]

    def set_c2w(self, c2w: Tensor) -> None:
        """Replace the pose estimate (detached float32 copy on this keyframe's device)."""
        self.c2w = c2w.detach().to(device=self.rgb.device, dtype=torch.float32).clone()

    @property
    def w2c(self) -> Tensor:
        return torch.linalg.inv(self.c2w)


def overlap_fractions(
    depth: Tensor,  # [H, W] current frame depth
    c2w: Tensor,  # [4, 4] current frame pose estimate
    keyframes: list[Keyframe],
    camera: Camera,
    num_samples: int,
    rng: np.random.Generator,
) -> Tensor:
    """[K] fraction of sampled valid pixels of the current frame that project inside each
    keyframe's image (in front of its camera)."""
    if not keyframes:
        return torch.zeros(0)
    pts, _ = backproject_pixels(depth, camera, c2w)
    if pts.shape[0] == 0:
        return torch.zeros(len(keyframes))
    if pts.shape[0] > num_samples:
        sel = torch.from_numpy(rng.choice(pts.shape[0], num_samples, replace=False)).to(pts.device)
        pts = pts[sel]
    # all keyframes at once ([K, M]): the cost of a call stays a few torch ops as the number of
    # keyframes grows with the sequence (one op chain per keyframe cost ~0.5 ms each)
    w2c = torch.linalg.inv(torch.stack([kf.c2w.to(pts.dtype) for kf in keyframes]))  # [K, 4, 4]
    w = w2c[:, :3, :, None]  # [K, 3, 4, 1]: rows of R | t, broadcast over the M points
    p0, p1, p2 = pts[:, 0], pts[:, 1], pts[:, 2]
    x, y, z = (
        ((w[:, k, 0] * p0 + w[:, k, 1] * p1) + w[:, k, 2] * p2) + w[:, k, 3] for k in range(3)
    )
    zs = torch.where(z > 1e-6, z, torch.ones_like(z))
    u = camera.fx * x / zs + camera.cx
    v = camera.fy * y / zs + camera.cy
    inside = (z > 1e-6) & (u >= -0.5) & (u <= camera.width - 0.5)
    inside &= (v >= -0.5) & (v <= camera.height - 0.5)
    return inside.float().mean(1).cpu()


def select_window(
    depth: Tensor,
    c2w: Tensor,
    keyframes: list[Keyframe],
    camera: Camera,
    k: int,
    num_samples: int = 1600,
    min_overlap: float = 0.05,
    rng: np.random.Generator | None = None,
) -> list[int]:
    """Indices (into ``keyframes``) of the ``k`` most-overlapping keyframes with overlap of at
    least ``min_overlap``, most overlapping first (ties: the more recent keyframe first)."""
    if k <= 0 or not keyframes:
        return []
    rng = rng or np.random.default_rng(0)
    frac = overlap_fractions(depth, c2w, keyframes, camera, num_samples, rng)
    order = sorted(range(len(keyframes)), key=lambda i: (-float(frac[i]), -i))
    return [i for i in order if float(frac[i]) >= min_overlap][:k]
