"""Pruning strategy: remove transparent and over-large Gaussians after mapping.

Defaults are those of the ``[prune]`` config section (:class:`sgtool.config.PruneConfig`, which
builds it with :meth:`~sgtool.config.PruneConfig.strategy`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sgtool.config import PruneConfig
from sgtool.map.gaussian_map import GaussianMap

_DEFAULTS = PruneConfig()


@dataclass
class PruneStrategy:
    min_opacity: float = _DEFAULTS.min_opacity  # remove Gaussians less opaque than this
    max_radius_fraction: float = _DEFAULTS.max_radius_fraction  # ... or with radius above
    # this x the scene radius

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
