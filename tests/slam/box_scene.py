"""A tiny analytic RGB-D scene for SLAM tests: a camera inside a textured, labelled box.

Ray-cast per pixel (no renderer involved): depth is the camera z of the first wall hit, colour
a smooth per-wall texture, label the wall id (6 classes).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sgtool.data.types import ClassInfo, Frame, Sequence
from sgtool.geometry.camera import Camera

LO = np.array([-2.0, -1.5, -1.0])
HI = np.array([2.0, 1.5, 4.0])
BASE = np.array(
    [
        [0.8, 0.3, 0.2],
        [0.2, 0.7, 0.3],
        [0.3, 0.3, 0.8],
        [0.8, 0.8, 0.2],
        [0.6, 0.2, 0.7],
        [0.2, 0.7, 0.8],
    ]
)


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def box_pose(i: int, step_m: float = 0.01, yaw_deg: float = 0.3) -> np.ndarray:
    c2w = np.eye(4)
    c2w[:3, :3] = _rot_y(np.radians(yaw_deg * i))
    c2w[:3, 3] = [step_m * i, 0.3 * step_m * i, 0.5 * step_m * i]
    return c2w


def render_box(camera: Camera, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb [H,W,3] float32, depth [H,W] float32 metres, labels [H,W] int64)."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
    d_cam = np.stack(
        [(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1
    )
    d = d_cam @ c2w[:3, :3].T
    o = c2w[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = (HI - o) / d
        t_lo = (LO - o) / d
    t_axis = np.where(d > 0, t_hi, t_lo)
    t_axis = np.where(np.abs(d) < 1e-12, np.inf, t_axis)
    axis = t_axis.argmin(-1)
    t = t_axis.min(-1)
    side = np.take_along_axis(d, axis[..., None], -1)[..., 0] > 0
    wall = axis * 2 + side.astype(np.int64)
    p = o + t[..., None] * d
    # texture from the two in-plane coordinates of the hit point
    a = np.where(
        axis[..., None] == 0,
        p[..., [1, 2]],
        np.where(axis[..., None] == 1, p[..., [0, 2]], p[..., [0, 1]]),
    )
    tex = (
        0.5
        + 0.25 * np.sin(3.0 * a[..., 0]) * np.cos(2.5 * a[..., 1])
        + 0.15 * np.sin(7.0 * a[..., 0] + 5.0 * a[..., 1])
    )
    rgb = np.clip(BASE[wall] * tex[..., None] * 1.3, 0, 1).astype(np.float32)
    return rgb, t.astype(np.float32), wall.astype(np.int64)


class BoxSequence(Sequence):
    format_name = "box"

    def __init__(
        self,
        n: int = 6,
        width: int = 40,
        height: int = 30,
        step_m: float = 0.01,
        bad_frames: tuple[int, ...] = (),
        with_poses: bool = True,
    ):
        f = 0.9 * width
        cam = Camera(width, height, f, f, (width - 1) / 2, (height - 1) / 2)
        super().__init__(Path("box"), cam, name="box")
        self.n, self.step_m, self.bad, self.with_poses = n, step_m, set(bad_frames), with_poses
        self.classes = ClassInfo(
            [f"wall{i}" for i in range(6)], [tuple(int(255 * c) for c in b) for b in BASE]
        )

    def __len__(self) -> int:
        return self.n

    @property
    def has_poses(self) -> bool:
        return self.with_poses

    @property
    def has_labels(self) -> bool:
        return True

    def load(self, i: int) -> Frame:
        c2w = box_pose(i, self.step_m)
        rgb, depth, labels = render_box(self.camera, c2w)
        if i in self.bad:
            depth = np.full_like(depth, np.nan)
        return Frame(i, i / 30.0, rgb, depth, c2w if self.with_poses else None, labels)
