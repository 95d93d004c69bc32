"""Tracking: optimise one camera pose against the frozen map.

The pose is parametrised as the world-to-camera rotation (an unnormalised quaternion,
re-normalised inside :func:`~sgtool.geometry.se3.quaternion_to_matrix`) and translation; Adam
minimises ``0.5 L1(rgb) + 1.0 L1(depth)`` over pixels with silhouette > 0.99 and valid depth,
and the best pose seen (lowest loss) is returned. With ``backtrack`` = f in (0, 1) a step that
raises the loss is undone (back to the best pose, its gradient reused) and both learning
rates are multiplied by f, so a start close to the optimum is not thrown out by Adam's first
full-size steps; with ``converge_patience`` > 0 the loop stops
once the best loss has improved by less than ``converge_rel`` (relative) over that many steps.
A result is flagged ``failed`` when the loss is not finite, the pose moved further from the
initial guess than the configured bounds, the loss exploded against the recent median, or too
few tracked pixels are depth inliers.

:meth:`Tracker.track_from` is the robust entry point: given several initial guesses (constant
velocity, RGB-D odometry) it starts from the one with the lowest rendered loss and, when that
track fails, retries from the others; ``recovered`` says a retry saved the frame.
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
from sgtool.render import Renderer
from sgtool.slam.fused import FusedAdam, tracking_loss  # native on CPU float32, else torch
from sgtool.slam.timing import PhaseTimer


@dataclass
class TrackResult:
    c2w: Tensor  # [4, 4] float64 best camera-to-world
    loss: float  # loss at the returned pose
    initial_loss: float  # loss at the initial guess
    iterations: int
    failed: bool = False
    reason: str = ""
    inlier_share: float = math.nan  # tracked pixels with |depth error| < inlier_depth_m
    start: str = ""  # name of the initial guess the result started from
    recovered: bool = False  # the first start failed, a retry from another guess did not
    first_reason: str = ""  # why the first start failed (when recovered or failed)


class Tracker:
    """Frame-to-model tracking with a render backend; see the module docstring."""

    def __init__(
        self,
        cfg: TrackingConfig,
        camera: Camera,
        renderer: Renderer,
        timer: PhaseTimer | None = None,
    ):
        self.cfg = cfg
        self.camera = camera
        self.renderer = renderer
        self.timer = timer or PhaseTimer()  # track_* phases (the pipeline shares its own)
        self.last_inlier_share = math.nan

    def loss_at(
        self, gmap, rgb, depth, w2c: Tensor, mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Tracking loss and the pixel mask used, for a (differentiable) w2c.

        ``gmap`` is a :class:`GaussianMap` or the tuple ``(means, radii, rgb, opacity)`` of
        render inputs (precomputed once per track: the map is frozen).
        Without ``mask`` the pixels are those with silhouette > threshold and valid depth at
        this pose (fallback: silhouette > 0.5 when fewer than ``min_pixels``).
        ``self.last_inlier_share`` is set to the share of masked pixels whose rendered depth is
        within ``inlier_depth_m`` of the observation."""
        loss, mask, rdepth = self._loss(_inputs(gmap), rgb, depth, w2c, mask)
        with self.timer("track_loss"):
            self.last_inlier_share = self._inlier_share(rdepth, depth, mask)
        return loss, mask

    def _loss(
        self, inputs: tuple[Tensor, ...], rgb, depth, w2c: Tensor, mask: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """(loss, mask, rendered depth detached) at ``w2c``; see :meth:`loss_at`."""
        with self.timer("track_render"):
            out = self.renderer.render(*inputs, None, self.camera, w2c)
        with self.timer("track_loss"):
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
        return loss, mask, rdepth.detach()

    def _inlier_share(self, rdepth: Tensor, depth: Tensor, mask: Tensor) -> float:
        """Share of ``mask`` pixels whose rendered depth is within ``inlier_depth_m``."""
        n = int(mask.sum())
        close = ((rdepth - depth).abs() < self.cfg.inlier_depth_m) & mask
        return float(close.sum()) / n if n else 0.0

    def track(
        self,
        gmap: GaussianMap,
        rgb: Tensor,  # [H, W, 3]
        depth: Tensor,  # [H, W] metres
        init_c2w: Tensor,  # [4, 4] float64 initial guess
        reference_loss: float | None = None,  # running median of recent final losses
    ) -> TrackResult:
        cfg = self.cfg
        tm = self.timer
        frozen = _inputs(gmap)  # the map is frozen: exp / sigmoid once, not per iteration
        w2c0 = torch.linalg.inv(init_c2w.double()).to(rgb.dtype)
        q = matrix_to_quaternion(w2c0[:3, :3]).clone().requires_grad_(True)
        t = w2c0[:3, 3].clone().requires_grad_(True)
        # FusedAdam, not torch.optim.Adam: torch's first optimiser in a process imports
        # torch._dynamo (~3-4 s); the decay is ExponentialLR's (lr *= gamma after each step)
        opt = FusedAdam([{"params": [q], "lr": cfg.lr_quat}, {"params": [t], "lr": cfg.lr_trans}])
        gamma = cfg.lr_decay ** (1.0 / max(cfg.iterations, 1))
        best = (math.inf, q.detach().clone(), t.detach().clone())
        initial = math.nan
        share = math.nan
        it = 0
        mask = None  # fixed after the first render, so the optimiser cannot pick its pixels
        history: list[float] = []  # best loss after each iteration (convergence test)
        patience = cfg.converge_patience
        best_grad: tuple[Tensor, Tensor] | None = None  # gradient at the best pose (backtrack)
        n = 0
        for it in range(cfg.iterations + 1):
            with tm("track_render"):
                w2c = pose_from_quaternion_translation(q, t)
            first = mask is None
            loss, mask, rdepth = self._loss(frozen, rgb, depth, w2c, mask)
            with tm("track_loss"):
                if first:  # the mask is fixed from here on
                    n = int(mask.sum())
                val = float(loss.detach())
                if it == 0:
                    initial = val
                improved = math.isfinite(val) and n > 0 and val < best[0]
                if improved:
                    best = (val, q.detach().clone(), t.detach().clone())
                    share = self._inlier_share(rdepth, depth, mask)
            if it == cfg.iterations or (not math.isfinite(val) and best_grad is None):
                break
            history.append(best[0])
            if patience and len(history) > patience:
                old = history[-1 - patience]
                if old - best[0] <= cfg.converge_rel * old:
                    break
            if best_grad is not None and not improved:
                with tm("track_optimizer"):
                    # the step made the loss worse: back to the best pose, shorter steps
                    opt.zero_grad(set_to_none=True)
                    with torch.no_grad():
                        q.copy_(best[1])
                        t.copy_(best[2])
                    for group in opt.param_groups:
                        group["lr"] *= cfg.backtrack
                    q.grad, t.grad = best_grad[0].clone(), best_grad[1].clone()
            else:
                with tm("track_backward"):
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                if cfg.backtrack and improved:
                    best_grad = (q.grad.detach().clone(), t.grad.detach().clone())
            with tm("track_optimizer"):
                opt.step()
                for group in opt.param_groups:
                    group["lr"] *= gamma
        self.last_inlier_share = share
        best_loss, bq, bt = best
        w2c = pose_from_quaternion_translation(bq.double(), bt.double())
        c2w = torch.linalg.inv(w2c)
        result = TrackResult(c2w, best_loss, initial, it, inlier_share=share)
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
            elif (
                cfg.fail_factor and reference_loss and best_loss > cfg.fail_factor * reference_loss
            ):
                result.failed = True
                result.reason = (
                    f"loss {best_loss:.4g} > {cfg.fail_factor:g} x recent median "
                    f"{reference_loss:.4g}"
                )
            elif cfg.min_inlier_share and not share >= cfg.min_inlier_share:
                result.failed = True
                result.reason = (
                    f"{share:.0%} depth inliers (< {cfg.min_inlier_share:.0%} within "
                    f"{cfg.inlier_depth_m * 100:g} cm)"
                )
        if result.failed:
            result.c2w = init_c2w.double().clone()
        return result

    def initial_loss(self, gmap: GaussianMap, rgb: Tensor, depth: Tensor, c2w: Tensor) -> float:
        """Tracking loss at a pose (its own pixel set), inf when no pixel qualifies."""
        with torch.no_grad():
            w2c = torch.linalg.inv(c2w.double()).to(rgb.dtype)
            loss, mask, _ = self._loss(_inputs(gmap), rgb, depth, w2c, None)
        with self.timer("track_loss"):
            val = float(loss)
            return val if int(mask.sum()) > 0 and math.isfinite(val) else math.inf

    def track_from(
        self,
        gmap: GaussianMap,
        rgb: Tensor,  # [H, W, 3]
        depth: Tensor,  # [H, W] metres
        guesses: list[tuple[str, Tensor]],  # (name, [4, 4] float64 c2w), first = default
        reference_loss: float | None = None,
        by_loss: bool = True,  # False: try the guesses in the given order
    ) -> TrackResult:
        """Track from the guess with the lowest rendered loss; on failure retry from the
        others (in order of their loss). The returned result is the first success or, when
        every start failed, the last failure (``c2w`` = the best-loss guess). With
        ``by_loss`` False the guesses are tried in the given order (no loss renders) and a
        result that failed everywhere keeps the first guess.

        A guess closer than 1 mm and 0.05 deg to an earlier one counts as the same start."""
        starts: list[tuple[float, int, str, Tensor]] = []
        for k, (name, c2w) in enumerate(guesses):
            c2w = c2w.double()
            if any(_close(c2w, s[3]) for s in starts):
                continue
            loss = self.initial_loss(gmap, rgb, depth, c2w) if by_loss else 0.0
            starts.append((loss, k, name, c2w))
        starts.sort(key=lambda s: (s[0], s[1]))
        first: TrackResult | None = None
        res = None
        for _, _, name, c2w in starts:
            res = self.track(gmap, rgb, depth, c2w, reference_loss)
            res.start = name
            if not res.failed:
                if first is not None:
                    res.recovered, res.first_reason = True, f"{first.start}: {first.reason}"
                return res
            first = first or res
        assert res is not None and first is not None
        res.first_reason = f"{first.start}: {first.reason}"
        res.c2w = starts[0][3].clone()
        return res


def _inputs(gmap) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Detached (means, radii, rgb, opacity) of a frozen map (or such a tuple as given)."""
    if isinstance(gmap, tuple):
        return gmap[:4]
    with torch.no_grad():
        return tuple(v.detach() for v in gmap.render_inputs()[:4])


def _close(a: Tensor, b: Tensor, tol_m: float = 1e-3, tol_deg: float = 0.05) -> bool:
    return float((a[:3, 3] - b[:3, 3]).norm()) < tol_m and rotation_angle_deg(a, b) < tol_deg
