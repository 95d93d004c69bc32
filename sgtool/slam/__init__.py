"""Semantic Gaussian SLAM: tracker, mapper, keyframes, losses and the pipeline loop."""

from sgtool.slam.pipeline import FrameStats, SlamPipeline

__all__ = ["FrameStats", "SlamPipeline"]
