"""Mapping: optimise the Gaussians (and the classifier head) on a window of views.

Each iteration renders one view of the window (the current frame with probability
``current_frame_share``, else a uniformly chosen window keyframe) at its pose estimate and
takes an Adam step on

    L = w_f L1(feature) + w_ce CE(labels) + w_rgb ((1-l) L1 + l (1 - SSIM))(rgb) + w_d L1(depth)

over valid-depth pixels (feature / CE only on labelled pixels). The L1, L1 + SSIM and semantic
(feature L1 + classifier cross-entropy) terms and the Adam step are the fused native kernels
of :mod:`sgtool.slam.fused` on CPU (torch's losses and fused Adam on CUDA). The optimiser is
rebuilt on every call, so adding or removing Gaussians between calls needs no optimiser-state
surgery.

Only the Gaussians some view of the call can see are optimised (``visible_subset``, with the
native, reference and dense renderers): one culling pass per view picks them
(:func:`~sgtool.render.projection.visible_in_any`), renders, backward passes and Adam run on
that subset (:class:`~sgtool.map.subset.MapSubset`), and it is written back at the end. This
is exact: every other Gaussian is culled in every view of the call, so its gradient is
exactly zero at every step, and Adam, whose state starts at zero in each call, leaves such a
parameter bitwise unchanged; the subset keeps the map's order, and the renderer's depth sort
is stable, so every render is bitwise the full map's. Per-iteration work is then
proportional to what the window sees, not to the map.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from sgtool.config import MappingConfig
from sgtool.geometry.camera import Camera
from sgtool.geometry.se3 import c2w_to_w2c
from sgtool.map.gaussian_map import GaussianMap
from sgtool.map.subset import MapSubset
from sgtool.render import Renderer
from sgtool.render.projection import CULLS_LIKE_PROJECTION, visible_in_any
from sgtool.slam.fused import FusedAdam, l1_loss, rgb_mapping_loss, semantic_loss
from sgtool.slam.keyframes import Keyframe
from sgtool.slam.timing import PhaseTimer


def mapping_loss(
    out,
    view: Keyframe,
    cfg: MappingConfig,
    classifier: torch.nn.Module | None,
    valid: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Weighted mapping loss of one render ``out`` against ``view``; returns (loss, terms).
    ``valid`` [H, W] bool: the view's valid-depth pixels (``view.depth > 0`` when None)."""
    loss, terms = _mapping_loss_tensors(out, view, cfg, classifier, valid)
    return loss, _floats(terms)


def _mapping_loss_tensors(
    out, view: Keyframe, cfg: MappingConfig, classifier, valid: torch.Tensor | None
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """:func:`mapping_loss` with the terms left as 0-d tensors (read only when reported)."""
    if valid is None:
        valid = view.depth > 0
    terms = {
        "rgb": rgb_mapping_loss(out.rgb, view.rgb, valid, cfg.ssim_lambda),
        "depth": l1_loss(out.depth, view.depth, valid),
    }
    loss = cfg.rgb_weight * terms["rgb"] + cfg.depth_weight * terms["depth"]
    if classifier is not None and view.labels is not None:
        sem, terms["feature"], terms["ce"] = semantic_loss(
            out.features, view.feature_target, view.labels, valid, classifier,
            cfg.feature_weight, cfg.ce_weight,
        )  # fmt: skip
        loss = loss + sem
    return loss, terms


def _floats(terms: dict[str, torch.Tensor]) -> dict[str, float]:
    return {k: float(v.detach()) for k, v in terms.items()}


def make_adam(groups: list[dict], device: torch.device) -> torch.optim.Optimizer:
    """Adam over ``groups``: :class:`~sgtool.slam.fused.FusedAdam` (one native call per step)
    on CPU, torch's fused Adam on CUDA (never the native kernels on CUDA tensors)."""
    if device.type == "cpu":
        return FusedAdam(groups)
    return torch.optim.Adam(groups, fused=device.type == "cuda")


class Mapper:
    def __init__(
        self,
        cfg: MappingConfig,
        camera: Camera,
        renderer: Renderer,
        timer: PhaseTimer | None = None,
        visible_subset: bool = True,
    ):
        self.cfg = cfg
        self.camera = camera
        self.renderer = renderer
        self.timer = timer or PhaseTimer()  # map_* phases (the pipeline shares its own)
        # optimise only the Gaussians the call's views see (exact; see the module docstring)
        self.visible_subset = visible_subset and renderer.backend in CULLS_LIKE_PROJECTION
        self.last_subset_size = -1  # Gaussians optimised by the last call (-1: whole map)

    def optimize(
        self,
        gmap: GaussianMap,
        classifier: torch.nn.Module | None,
        current: Keyframe,
        window: list[Keyframe],
        iterations: int,
        rng: np.random.Generator,
        lr_means: float | None = None,
    ) -> dict[str, float]:
        """Run ``iterations`` Adam steps in place on ``gmap`` (and ``classifier``);
        ``lr_means`` overrides the configured learning rate of the centres."""
        cfg = self.cfg
        tm = self.timer
        if iterations <= 0 or len(gmap) == 0:
            return {"iterations": 0}
        w2cs = [c2w_to_w2c(current.c2w)] + [c2w_to_w2c(kf.c2w) for kf in window]
        full, subset = gmap, None
        with tm("map_optimizer"):
            if self.visible_subset:
                seen = visible_in_any(gmap.means, gmap.radii, self.camera, w2cs, self.renderer.near)
                subset = MapSubset.take(gmap, seen)
                gmap = subset.sub
            self.last_subset_size = -1 if subset is None else len(subset)
            for v in gmap.params.values():
                v.requires_grad_(True)
            lrs = cfg.param_lrs()
            if lr_means is not None:
                lrs["means"] = lr_means
            groups = [{"params": [gmap.params[k]], "lr": lr} for k, lr in lrs.items()]
            if classifier is not None:
                groups.append({"params": list(classifier.parameters()), "lr": cfg.lr_classifier})
            opt = make_adam(groups, gmap.device)
        views = [current] + list(window)
        valid: dict[int, torch.Tensor] = {}  # each view's valid-depth mask, made once a call
        terms: dict[str, torch.Tensor] = {}
        for _ in range(iterations):
            if window and rng.random() >= cfg.current_frame_share:
                j = 1 + int(rng.integers(len(window)))
            else:
                j = 0
            view = views[j]
            with tm("map_render"):
                out = self.renderer.render_map(
                    gmap, self.camera, w2cs[j], features=classifier is not None
                )
            with tm("map_loss"):
                if j not in valid:
                    valid[j] = view.depth > 0
                loss, terms = _mapping_loss_tensors(out, view, cfg, classifier, valid[j])
                finite = math.isfinite(loss.item())
            if not finite:
                break
            with tm("map_backward"):
                opt.zero_grad(set_to_none=True)
                loss.backward()
            with tm("map_optimizer"):
                opt.step()
        last = _floats(terms)  # the terms of the last iteration run (the reported ones)
        for k in list(gmap.params):
            gmap.params[k] = gmap.params[k].detach()
        if subset is not None:
            with tm("map_optimizer"):
                subset.put_back(full)
        last["iterations"] = iterations
        return last
