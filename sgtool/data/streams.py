"""What the recording readers of ROS / RealSense bags, Record3D and Stray Scanner share:
pairing colour and depth streams by timestamp, the optional-extra import, ARKit's axes, and
the locator of a frame's two messages.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from sgtool.errors import DataError

#: colour and depth further apart than this are not a frame (``data.max_time_diff_ms``)
MAX_TIME_DIFF_MS = 20.0


@dataclass(frozen=True)
class StreamRefs:
    """Where one frame's colour and depth are (``RecordedFrame.key``): format-specific refs
    and readable names for error messages (``rec.bag:/camera/rgb/image_color#12``)."""

    rgb: Any
    depth: Any
    rgb_name: str
    depth_name: str


def clean_depth(depth_m: np.ndarray) -> np.ndarray:
    """[H, W] float32 metres with NaN, inf and negative values set to 0 (invalid)."""
    d = np.asarray(depth_m, dtype=np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, np.float32(0.0)).astype(np.float32)


def import_extra(module: str, extra: str, package: str, path: object) -> Any:
    """Import an optional reader library; DataError naming the extra to install when absent."""
    from sgtool.data.recording import missing_extra

    try:
        return importlib.import_module(module)
    except ImportError:
        raise missing_extra(path, what=f"extra {extra}", extra=extra, package=package) from None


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
