"""Geometry: cameras, SE(3), projection, back-projection, warping, trajectory alignment.

Pixel convention (used everywhere in sgtool): OpenCV's. Pixel (u, v) -- column u, row v --
has its centre at the continuous image coordinate (u, v); a pixel covers [u - 0.5, u + 0.5).
So ``cx = (width - 1) / 2`` is the exact image centre (Replica's cx = 599.5 for width 1200).
Camera frame: x right, y down, z forward.
"""

from sgtool.geometry.camera import Camera

_SE3 = (
    "c2w_to_w2c",
    "matrix_to_quaternion",
    "pose_from_quaternion_translation",
    "quaternion_to_matrix",
)


def __getattr__(name: str):
    # SE(3) helpers need torch; import them lazily so the data layer stays torch-free.
    if name in _SE3:
        from sgtool.geometry import se3

        return getattr(se3, name)
    raise AttributeError(f"module 'sgtool.geometry' has no attribute {name!r}")


__all__ = [
    "Camera",
    "c2w_to_w2c",
    "matrix_to_quaternion",
    "pose_from_quaternion_translation",
    "quaternion_to_matrix",
]
