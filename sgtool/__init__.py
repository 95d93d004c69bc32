"""sgtool: dense semantic SLAM with 3D Gaussian Splatting (SemGauss-SLAM)."""

__version__ = "0.1.0"
