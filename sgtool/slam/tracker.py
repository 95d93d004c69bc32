"""Tracking: optimise one camera pose against the frozen map.

The pose is parametrised as the world-to-camera rotation (an unnormalised quaternion,
re-normalised inside :func:`~sgtool.geometry.se3.quaternion_to_matrix`) and translation; Adam
minimises ``0.5 L1(rgb) + 1.0 L1(depth)`` over pixels with silhouette > 0.99 and valid depth,
and the best pose seen (lowest loss) is returned. A result is flagged ``failed`` when the loss is
not finite, or the pose moved further from the initial guess than the configured bounds; the
caller then keeps the initial (constant-velocity) guess.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from sgtool.config import TrackingConfig
from sgtool.geometry.camera import Camera
from sgtool.geometry.se3 import (
    matrix_to_quaternion,
    pose_from_quaternion_translation,
    rotation_angle_deg,
)
from sgtool.map.gaussian_map import GaussianMap
from sgtool.render import render
from sgtool.slam.losses import tracking_loss


@dataclass
class TrackResult:
    c2w: Tensor  # [4, 4] float64 best camera-to-world
    loss: float  # loss at the returned pose
    initial_loss: float  # loss at the initial guess
    iterations: int
    failed: bool = False
    reason: str = ""


class Tracker:
    """Frame-to-model tracking with a render backend; see the module docstring."""

    def __init__(self, cfg: TrackingConfig, camera: Camera, backend: str = "auto", near=0.01):
        self.cfg = cfg
        self.camera = camera
        self.backend = backend
        self.near = near

    def loss_at(
        self, gmap, rgb, depth, w2c: Tensor, mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Tracking loss and the pixel mask used, for a (differentiable) w2c.

        Without ``mask`` the pixels are those with silhouette > threshold and valid depth at
        this pose (fallback: silhouette > 0.5 when fewer than ``min_pixels``)."""
        means, radii, colors, opacity, _ = gmap.render_inputs()
        out = render(
            means, radii, colors, opacity, None, self.camera, w2c, backend=self.backend,
            near=self.near,
        )  # fmt: skip
        if mask is None:
            valid = depth > 0
            sil = out.silhouette.detach()
            mask = valid & (sil > self.cfg.sil_threshold)
            if int(mask.sum()) < self.cfg.min_pixels:
                mask = valid & (sil > 0.5)
        rdepth = out.depth
        if self.cfg.normalize_depth:
            rdepth = rdepth / out.silhouette.clamp_min(1e-3)
        loss = tracking_loss(
            out.rgb, rdepth, rgb, depth, mask, self.cfg.rgb_weight, self.cfg.depth_weight
        )
        return loss, mask

    def track(
        self,
        gmap: GaussianMap,
        rgb: Tensor,  # [H, W, 3]
        depth: Tensor,  # [H, W] metres
        init_c2w: Tensor,  # [4, 4] float64 initial guess
        reference_loss: float | None = None,  # running median of recent final losses
    ) -> TrackResult:
        cfg = self.cfg
        frozen = gmap.detached()
        w2c0 = torch.linalg.inv(init_c2w.double()).to(rgb.dtype)
        q = matrix_to_quaternion(w2c0[:3, :3]).clone().requires_grad_(True)
        t = w2c0[:3, 3].clone().requires_grad_(True)
        opt = torch.optim.Adam(
            [{"params": [q], "lr": cfg.lr_quat}, {"params": [t], "lr": cfg.lr_trans}]
        )
        gamma = cfg.lr_decay ** (1.0 / max(cfg.iterations, 1))
        sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma)
        best = (math.inf, q.detach().clone(), t.detach().clone())
        initial = math.nan
        it = 0
        mask = None  # fixed after the first render, so the optimiser cannot pick its pixels
        for it in range(cfg.iterations + 1):
            w2c = pose_from_quaternion_translation(q, t)
            loss, mask = self.loss_at(frozen, rgb, depth, w2c, mask)
            n = int(mask.sum())
            val = float(loss.detach())
            if it == 0:
                initial = val
            if math.isfinite(val) and n > 0 and val < best[0]:
                best = (val, q.detach().clone(), t.detach().clone())
            if it == cfg.iterations or not math.isfinite(val):
                break
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
        best_loss, bq, bt = best
        w2c = pose_from_quaternion_translation(bq.double(), bt.double())
        c2w = torch.linalg.inv(w2c)
        result = TrackResult(c2w, best_loss, initial, it)
        if not math.isfinite(best_loss):
            result.failed, result.reason = True, "tracking loss is not finite"
        else:
            jump = float((c2w[:3, 3] - init_c2w[:3, 3].double()).norm())
            ang = rotation_angle_deg(c2w, init_c2w)
            if jump > cfg.max_jump_m:
                result.failed, result.reason = True, f"pose jumped {jump:.3f} m from the guess"
            elif ang > cfg.max_jump_deg:
                result.failed, result.reason = True, f"pose turned {ang:.1f} deg from the guess"
            elif reference_loss and best_loss > cfg.explode_factor * reference_loss:
                result.failed = True
                result.reason = (
                    f"loss {best_loss:.4g} exploded (recent median {reference_loss:.4g})"
                )
        if result.failed:
            result.c2w = init_c2w.double().clone()
        return result
