"""Densification strategy: add Gaussians where the map does not explain the observation.

gsplat-style: a small dataclass with hyper-parameters as fields and one hook,
:meth:`DensifyStrategy.step_pre_mapping`, the mapper calls before optimising a frame. The
``[densify]`` config section (``sgtool.config.DensifyConfig``) builds it with its
``strategy()``; the import runs that way only (config -> map), so the defaults below are
written out and ``tests/test_config.py`` checks they equal the config section's.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sgtool.geometry.camera import Camera
from sgtool.map.gaussian_map import GaussianMap
from sgtool.map.init import gaussians_from_frame


@dataclass
class DensifyStrategy:
    sil_threshold: float = 0.5  # add where the rendered silhouette is below
    depth_error_factor: float = 50.0  # ... or rendered depth is behind by > factor x median error
    subsample: int = 1  # every k-th candidate pixel along rows and columns
    init_opacity: float = 0.99  # opacity of new Gaussians
    radius_factor: float = 0.8  # radius = factor x depth / focal length

    def candidates(
        self,
        silhouette: Tensor,  # [H, W] rendered
        rendered_depth: Tensor,  # [H, W] rendered, metres
        depth: Tensor,  # [H, W] observed, metres, 0 = invalid
    ) -> Tensor:
        """[H, W] bool: valid-depth pixels with silhouette < threshold, or where the rendered
        depth lies behind the observed one by more than factor x the median depth error."""
        valid = depth > 0
        err = (rendered_depth - depth).abs()
        med = err[valid].median() if bool(valid.any()) else err.new_zeros(())
        behind = (rendered_depth > depth) & (err > self.depth_error_factor * med)
        return valid & ((silhouette < self.sil_threshold) | behind)

    @torch.no_grad()
    def step_pre_mapping(
        self,
        gmap: GaussianMap,
        silhouette: Tensor,  # [H, W]
        rendered_depth: Tensor,  # [H, W]
        rgb: Tensor,  # [H, W, 3]
        depth: Tensor,  # [H, W]
        feature_target: Tensor,  # [H, W, F]
        camera: Camera,
        c2w: Tensor,  # [4, 4]
    ) -> int:
        """Append new Gaussians at candidate pixels; returns how many were added."""
        mask = self.candidates(silhouette, rendered_depth, depth)
        if not bool(mask.any()):
            return 0
        new = gaussians_from_frame(
            rgb, depth, feature_target, camera, c2w, mask=mask, subsample=self.subsample,
            opacity=self.init_opacity, radius_factor=self.radius_factor,
        )  # fmt: skip
        gmap.append(new)
        return len(new)
