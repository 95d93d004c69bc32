"""A subset of a map's Gaussians as its own leaf tensors, written back in place afterwards.

Mapping optimises the Gaussians a window of views can see. :meth:`MapSubset.take` copies the
selected rows into a small :class:`~sgtool.map.gaussian_map.GaussianMap` (same order as in
the map, so a stable depth sort composites them in the same order), the optimiser works on
it, and :meth:`MapSubset.put_back` writes its rows back into the full map. Rows outside the
subset are not touched.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sgtool.map.gaussian_map import PARAM_NAMES, GaussianMap


@dataclass
class MapSubset:
    index: Tensor  # [M] int64 ascending rows of the full map
    sub: GaussianMap  # the M selected Gaussians (fresh leaf tensors)

    @classmethod
    @torch.no_grad()
    def take(cls, gmap: GaussianMap, mask: Tensor) -> MapSubset:
        """The Gaussians where ``mask`` [N] bool is True, copied out of ``gmap``."""
        index = torch.nonzero(mask.to(gmap.device)).squeeze(1)
        sub = GaussianMap({k: gmap.params[k].detach()[index] for k in PARAM_NAMES})
        return cls(index, sub)

    @torch.no_grad()
    def put_back(self, gmap: GaussianMap) -> None:
        """Write the subset's (optimised) rows into ``gmap``'s parameters in place (the map
        must still have the rows it had at :meth:`take`); the map's tensors end detached."""
        for k in PARAM_NAMES:
            full = gmap.params[k].detach()
            full[self.index] = self.sub.params[k].detach()
            gmap.params[k] = full

    def __len__(self) -> int:
        return int(self.index.numel())
