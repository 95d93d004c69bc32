"""Geometry: cameras, SE(3), projection, back-projection, warping, trajectory alignment.

Pixel convention (used everywhere in sgtool): OpenCV's. Pixel (u, v) -- column u, row v --
has its centre at the continuous image coordinate (u, v); a pixel covers [u - 0.5, u + 0.5).
So ``cx = (width - 1) / 2`` is the exact image centre (Replica's cx = 599.5 for width 1200).
Camera frame: x right, y down, z forward.
"""

from sgtool.geometry.camera import Camera
from sgtool.geometry.se3 import (
    c2w_to_w2c,
    matrix_to_quaternion,
    pose_from_quaternion_translation,
    quaternion_to_matrix,
)

__all__ = [
    "Camera",
    "c2w_to_w2c",
    "matrix_to_quaternion",
    "pose_from_quaternion_translation",
    "quaternion_to_matrix",
]
