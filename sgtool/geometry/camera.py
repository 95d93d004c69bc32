"""Pinhole camera intrinsics (OpenCV convention, pixel centres at integer coordinates)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels.

    Attributes:
        width, height: image size in pixels.
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels (pixel (u, v) has its centre at (u, v)).
        distortion: OpenCV coefficients (k1, k2, p1, p2, k3) of the raw images, or None.
            Loaders undistort images, so the frames they return have ``distortion=None``.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] | None = None

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - standard name
        """3x3 intrinsic matrix, float64."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    def scaled(self, factor: float) -> Camera:
        """Intrinsics of the image resized by ``factor`` (0.5 halves each side).

        Pixel centres stay at integer coordinates, so ``c' = (c + 0.5) * factor - 0.5``.
        """
        width = int(round(self.width * factor))
        height = int(round(self.height * factor))
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def resized(self, width: int, height: int) -> Camera:
        """Intrinsics of the image resized to ``width`` x ``height`` (each axis on its own;
        pixel centres stay at integer coordinates, as in :meth:`scaled`)."""
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            width=int(width),
            height=int(height),
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def cropped(self, edge: int) -> Camera:
        """Intrinsics after removing ``edge`` pixels from every border."""
        if edge == 0:
            return self
        return replace(
            self,
            width=self.width - 2 * edge,
            height=self.height - 2 * edge,
            cx=self.cx - edge,
            cy=self.cy - edge,
        )

    def to_dict(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "distortion": list(self.distortion) if self.distortion else None,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        dist = d.get("distortion")
        return cls(
            width=int(d["width"]),
            height=int(d["height"]),
            fx=float(d["fx"]),
            fy=float(d["fy"]),
            cx=float(d["cx"]),
            cy=float(d["cy"]),
            distortion=tuple(float(x) for x in dist) if dist else None,
        )
