"""SLAM's frame path: the sequence opened at the SLAM resolution, its frames as tensors.

The data layer does all the selecting and resizing (:mod:`sgtool.data.base`,
:mod:`sgtool.data.resize`); SLAM opens its sequence with the run's ``data`` section
(:func:`open_slam_sequence`) and :func:`prepare_frame` turns each frame into tensors on the SLAM
device with the depth cut (:mod:`sgtool.data.slam_frame`, shared with eval).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sgtool.config import DataConfig
from sgtool.data.slam_frame import SlamFrame, prepare_frame
from sgtool.data.types import Sequence
from sgtool.errors import ConfigError

__all__ = ["SlamFrame", "check_opened", "open_slam_sequence", "prepare_frame", "sequence_options"]


def sequence_options(cfg: DataConfig) -> dict[str, Any]:
    """The :func:`sgtool.data.open_sequence` keywords of a run's ``data`` section
    (``max_frames`` stays with the pipeline)."""
    return dict(start=cfg.start, stride=cfg.stride, downscale=cfg.downscale, crop=cfg.crop)


def open_slam_sequence(path: str | Path, fmt: str | None, cfg: DataConfig) -> Sequence:
    """Open ``path`` (format ``fmt``, None = detect) at the SLAM resolution and selection."""
    from sgtool.data import open_sequence, reader_options

    return open_sequence(path, fmt, **sequence_options(cfg), **reader_options(cfg))


def check_opened(sequence: Sequence, cfg: DataConfig) -> None:
    """ConfigError unless ``sequence`` was opened with ``cfg``'s selection and resize."""
    want = sequence_options(cfg)
    have = {k: getattr(sequence, k) for k in want}
    if have != {k: type(have[k])(v) for k, v in want.items()}:
        diff = ", ".join(f"{k}={have[k]} (config {want[k]})" for k in want if have[k] != want[k])
        raise ConfigError(
            f"{sequence.path}: the sequence was opened with {diff}; open it with "
            "sgtool.slam.frames.open_slam_sequence(path, format, config.data)"
        )
