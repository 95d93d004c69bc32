"""Auto-detection of a dataset folder's format (``--format`` overrides it)."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path

from sgtool.data.types import Sequence
from sgtool.errors import DataError

#: format -> (module, opener function name), in detection order (most specific first).
_OPENERS = {
    "mkv": ("sgtool.data.mkv", "open_mkv", "is_mkv"),
    "sens": ("sgtool.data.sens", "open_sens", "is_sens"),
    "nerfstudio": ("sgtool.data.nerfstudio", "open_nerfstudio", "is_nerfstudio"),
    "redwood": ("sgtool.data.redwood", "open_redwood", "is_redwood"),
    "realsense": ("sgtool.data.realsense", "open_realsense", "is_realsense"),
    "rosbag": ("sgtool.data.rosbag", "open_rosbag", "is_rosbag"),
    "record3d": ("sgtool.data.record3d", "open_record3d", "is_record3d"),
    "stray": ("sgtool.data.stray", "open_stray", "is_stray"),
    "folder": ("sgtool.data.folder", "open_folder", "is_folder"),
    "tum": ("sgtool.data.tum", "open_tum", "is_tum"),
    "scannet": ("sgtool.data.scannet", "open_scannet", "is_scannet"),
    "replica_semnerf": (
        "sgtool.data.replica_semnerf",
        "open_replica_semnerf",
        "is_replica_semnerf",
    ),
    "replica": ("sgtool.data.replica", "open_replica", "is_replica"),
}


def opener(format: str) -> Callable[..., Sequence]:  # noqa: A002
    module, fn, _ = _OPENERS[format]
    return getattr(importlib.import_module(module), fn)


#: format -> the entries its detection looks for (a trailing / = a folder), to name what a
#: near miss lacks
_SIGNATURES = {
    "folder": ("camera.json", "rgb/", "depth/"),
    "tum": ("rgb.txt", "depth.txt", "rgb/", "depth/"),
    "scannet": ("color/", "depth/", "intrinsic/"),
    "replica_semnerf": ("rgb/", "depth/", "traj_w_c.txt"),
    "replica": ("results/", "traj.txt"),
}


def detect_format(path: Path) -> str:
    """Name of the format of the folder or recording file ``path``; DataError when none
    matches (naming what the nearest folder format lacks, when some of its entries are there)."""
    path = Path(path)
    for name, (module, _, test) in _OPENERS.items():
        if getattr(importlib.import_module(module), test)(path):
            return name
    if path.is_file():
        raise DataError(
            f"{path} is not a recording of any known format (ROS / RealSense .bag, ROS 2 "
            ".mcap / .db3, Record3D .r3d, Azure Kinect .mkv, ScanNet .sens); see docs/data.md "
            "or pass --format"
        )
    near = nearest_format(path)
    if near is not None:
        fmt, missing = near
        raise DataError(
            f"{path} is not a dataset folder of any known format: the nearest, {fmt}, also "
            f"needs {' and '.join(missing)} (see docs/formats/{fmt}.md); or pass --format"
        )
    raise DataError(
        f"{path} is not a dataset folder or recording of any known format ({', '.join(_OPENERS)}); "
        "see docs/formats/ or pass --format"
    )


def nearest_format(path: Path) -> tuple[str, list[str]] | None:
    """(format, its missing entries) of the format with the most of its entries in ``path``
    (ties: detection order); None when no format has any."""
    best: tuple[int, str, list[str]] | None = None
    for name, entries in _SIGNATURES.items():
        present = [e for e in entries if _has(path, e)]
        if present and (best is None or len(present) > best[0]):
            best = (len(present), name, [e for e in entries if e not in present])
    return None if best is None or not best[2] else (best[1], best[2])


def _has(path: Path, entry: str) -> bool:
    return (path / entry).is_dir() if entry.endswith("/") else (path / entry).is_file()
