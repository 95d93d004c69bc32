"""The semantic Gaussian map."""

from sgtool.map.gaussian_map import GaussianMap

__all__ = ["GaussianMap"]
