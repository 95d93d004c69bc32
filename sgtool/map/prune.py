"""Pruning strategy: remove transparent and over-large Gaussians after mapping.

The ``[prune]`` config section (``sgtool.config.PruneConfig``) builds it with its
``strategy()``; the import runs that way only (config -> map), so the defaults below are written
out and ``tests/test_config.py`` checks they equal the config section's.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sgtool.map.gaussian_map import GaussianMap


@dataclass
class PruneStrategy:
    min_opacity: float = 0.005  # remove Gaussians less opaque than this
    max_radius_fraction: float = 0.1  # ... or with radius above this x the scene radius

    def keep_mask(self, gmap: GaussianMap, scene_radius: float) -> Tensor:
        """[N] bool: Gaussians to keep (finite, opaque enough, not too large)."""
        p = gmap.params
        finite = torch.ones(len(gmap), dtype=torch.bool, device=gmap.device)
        for v in p.values():
            finite &= torch.isfinite(v.reshape(len(gmap), -1)).all(1)
        keep = finite & (gmap.opacity >= self.min_opacity)
        if scene_radius > 0:
            keep &= gmap.radii <= self.max_radius_fraction * scene_radius
        return keep

    @torch.no_grad()
    def step_post_mapping(self, gmap: GaussianMap, scene_radius: float) -> int:
        """Drop Gaussians failing :meth:`keep_mask`; returns how many were removed."""
        keep = self.keep_mask(gmap, scene_radius)
        removed = int((~keep).sum())
        if removed:
            gmap.keep(keep)
        return removed
