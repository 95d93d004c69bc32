"""What the recording formats share: frames decoded from a container, not read from files.

A recording (a ROS bag, a RealSense bag, a Record3D ``.r3d``, a Stray Scanner folder) lists its
frames as :class:`RecordedFrame` entries whose ``rgb`` / ``depth`` are readable names of the
messages (``rec.bag:/camera/rgb/image_color#12``, used in error messages) and whose
``rgb_ref`` / ``depth_ref`` are whatever the format needs to decode them. Selection, resizing,
undistortion and cropping stay with :class:`~sgtool.data.base.FileSequence`.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from sgtool.data.base import FileSequence, FrameFiles
from sgtool.data.resize import area_resize
from sgtool.errors import DataError

#: colour and depth further apart than this are not a frame (``data.max_time_diff_ms``)
MAX_TIME_DIFF_MS = 20.0


@dataclass
class RecordedFrame(FrameFiles):
    """One frame of a recording: ``rgb`` / ``depth`` name the messages, the refs locate them."""

    rgb_ref: Any = None
    depth_ref: Any = None


class RecordedSequence(FileSequence):
    """A :class:`FileSequence` whose raw frames come from :meth:`decode`.

    Attributes (besides FileSequence's):
        dropped_frames: colour frames left out for want of a depth frame within
            ``max_time_diff_ms`` (``sgtool info`` reports them).
        pose_source: where the ground-truth poses come from (``"device"``: the recording
            device's own tracking, e.g. ARKit; ``"topic /x"``), None without poses.
    """

    dropped_frames: int = 0
    pose_source: str | None = None

    def decode(self, e: RecordedFrame) -> tuple[np.ndarray, np.ndarray]:
        """Raw colour [h, w, 3] float32 in [0, 1] and depth [H, W] float32 metres of ``e``."""
        raise NotImplementedError

    def read_raw(self, e: FrameFiles) -> tuple[np.ndarray, np.ndarray]:
        raw = self.raw_camera
        rgb, depth = self.decode(e)
        if depth.shape != (raw.height, raw.width):
            raise DataError(
                f"depth {e.depth} is {depth.shape[1]}x{depth.shape[0]} but the recording's "
                f"camera is {raw.width}x{raw.height}; the recording is inconsistent"
            )
        if rgb.shape[:2] != depth.shape:
            if not self.resize_to_depth:
                raise DataError(
                    f"colour {e.rgb} is {rgb.shape[1]}x{rgb.shape[0]} but the depth is "
                    f"{depth.shape[1]}x{depth.shape[0]}; colour and depth must be registered"
                )
            rgb = area_resize(rgb, raw.width, raw.height)
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
        return rgb, depth


def import_extra(module: str, extra: str, package: str, path: object) -> Any:
    """Import an optional reader library; DataError naming the extra to install when absent."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise DataError(
            f"{path}: reading it needs the optional package {package}; install it with "
            f"pip install 'sgtool[{extra}]'"
        ) from None


def nearest(sorted_ts: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest entry of ``sorted_ts`` [M] for each ``t`` [N], and the gap [N]."""
    if len(sorted_ts) == 0:
        return np.zeros(len(t), dtype=np.int64), np.full(len(t), np.inf)
    j = np.clip(np.searchsorted(sorted_ts, t), 1, max(len(sorted_ts) - 1, 1))
    if len(sorted_ts) == 1:
        j = np.zeros(len(t), dtype=np.int64)
    else:
        left, right = sorted_ts[j - 1], sorted_ts[j]
        j = np.where(np.abs(t - left) <= np.abs(right - t), j - 1, j)
    return j, np.abs(sorted_ts[j] - t)


def associate(
    t_rgb: np.ndarray, t_depth: np.ndarray, max_time_diff_ms: float, where: str
) -> tuple[np.ndarray, np.ndarray, int]:
    """Pair each colour timestamp with the nearest depth timestamp (TUM's rule: a depth frame
    may serve two colour frames, the streams being unsynchronised).

    Args:
        t_rgb: [N] seconds, sorted; t_depth: [M] seconds, sorted.
        max_time_diff_ms: the largest colour-depth gap of a frame.
        where: what to name in the error (the file and topics).

    Returns:
        (colour indices kept [K], their depth indices [K], colour frames dropped).

    Raises:
        DataError: no colour frame has a depth partner.
    """
    if not max_time_diff_ms > 0:
        raise DataError(f"data.max_time_diff_ms must be > 0; got {max_time_diff_ms}")
    j, gap = nearest(t_depth, t_rgb)
    keep = gap <= max_time_diff_ms / 1000.0
    if not keep.any():
        closest = float(gap.min()) * 1000 if len(gap) else float("inf")
        raise DataError(
            f"{where}: no colour frame has a depth frame within {max_time_diff_ms:g} ms (the "
            f"closest pair is {closest:.1f} ms apart); raise --set data.max_time_diff_ms=... "
            "or check the topics"
        )
    return np.flatnonzero(keep), j[keep], int((~keep).sum())


def opengl_to_opencv(c2w: np.ndarray) -> np.ndarray:
    """A camera-to-world pose of a camera with OpenGL axes (x right, y up, z back: ARKit) as
    the same camera with OpenCV axes (x right, y down, z forward). [4, 4] -> [4, 4]."""
    return c2w @ np.diag([1.0, -1.0, -1.0, 1.0])
