"""The semantic Gaussian map: parameters, init from a frame, densify and prune strategies."""

from sgtool.map.densify import DensifyStrategy
from sgtool.map.gaussian_map import GaussianMap
from sgtool.map.init import backproject_pixels, gaussians_from_frame
from sgtool.map.prune import PruneStrategy

__all__ = [
    "DensifyStrategy",
    "GaussianMap",
    "PruneStrategy",
    "backproject_pixels",
    "gaussians_from_frame",
]
