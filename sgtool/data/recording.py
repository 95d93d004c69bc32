"""Sequences decoded from a recording (one file, or another toolkit's folder) in memory.

A recording format lists its frames as :class:`RecordedFrame` and implements
:meth:`RecordingSequence.read_raw`, returning the raw colour and the raw depth of one frame;
this class pairs them the same way for every format and then runs the shared
undistort / resize / crop steps of :class:`~sgtool.data.base.FileSequence`:

* colour and depth already aligned (``rig`` None): the depth's camera is the colour's;
* a depth camera with its own intrinsics and a depth-to-colour extrinsic (:class:`Rig`):
  ``register_depth=True`` (``data.register_depth``, the default) reprojects the depth into the
  colour camera (:func:`sgtool.data.registration.register_depth`); ``register_depth=False``
  keeps the depth camera's frame and resamples the colour
  (:func:`sgtool.data.registration.color_to_depth`). Ground-truth poses given for the colour
  camera are moved to the depth camera in that case.
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sgtool.data.base import FileSequence
from sgtool.data.registration import color_to_depth, register_depth
from sgtool.data.resize import area_resize
from sgtool.data.types import Frame
from sgtool.errors import DataError
from sgtool.geometry.camera import Camera


@dataclass
class RecordedFrame:
    """One raw frame of a recording: where to find it and its ground truth.

    Attributes:
        timestamp: seconds, from the recording.
        source_index: the frame's index among the recording's paired frames.
        key: format-specific locator (packet timestamps, byte offsets, file names).
        c2w: [4, 4] float64 camera-to-world of the colour camera (device pose or dataset
            ground truth), or None.
    """

    timestamp: float
    source_index: int
    key: Any = None
    c2w: np.ndarray | None = None
    labels: None = None  # recordings carry no labels (FileSequence.has_labels reads this)
    eval_labels: None = None


@dataclass(frozen=True)
class Rig:
    """A depth camera beside a colour camera.

    Attributes:
        depth_camera: raw depth-image intrinsics (with distortion).
        color_camera: raw colour-image intrinsics (with distortion).
        depth_to_color: [4, 4] rigid transform, depth-camera -> colour-camera coordinates
            (metres): ``X_color = T[:3, :3] @ X_depth + T[:3, 3]``.
    """

    depth_camera: Camera
    color_camera: Camera
    depth_to_color: np.ndarray


def missing_extra(path: Path, what: str, extra: str, package: str) -> DataError:
    """The one-line error for a reader whose optional dependency is not installed."""
    return DataError(
        f"reading {path} ({what}) needs {package}, an optional extra: "
        f"pip install 'sgtool[{extra}]' (or: pip install {package})"
    )


class RecordingSequence(FileSequence):
    """A sequence whose frames a format decodes itself (:meth:`read_raw`).

    Args:
        path: the recording (file or folder).
        camera: intrinsics of colour and depth when they are already aligned (``rig`` None);
            ignored otherwise.
        entries: every raw frame, in order.
        rig: the depth and colour cameras and their extrinsic, or None when aligned.
        register_depth: with a rig, reproject depth into the colour camera (True) or keep the
            depth camera's frame and resample colour (False).
        depth_scale: stored depth value per metre (informational; :meth:`read_raw` returns
            metres).
        options: start, stop, stride, downscale, crop as :func:`sgtool.data.open_sequence`.
    """

    def __init__(
        self,
        path: Path,
        camera: Camera | None,
        entries: list[RecordedFrame],
        *,
        rig: Rig | None = None,
        register_depth: bool = True,
        depth_scale: float = 1000.0,
        name: str | None = None,
        **options,
    ):
        if rig is None and camera is None:
            raise ValueError("a recording needs either a camera or a rig")
        self.rig = rig
        self.register_depth = bool(register_depth)
        raw = camera
        if rig is not None:
            raw = rig.color_camera if register_depth else rig.depth_camera
        path = Path(path)
        name = name or (path.stem if path.is_file() else None)
        super().__init__(path, raw, entries, depth_scale, name=name, **options)  # type: ignore[arg-type]
        if rig is not None and not register_depth:
            # poses are the colour camera's; the frames are now the depth camera's
            T = np.asarray(rig.depth_to_color, dtype=np.float64)
            for e in self.entries:
                if e.c2w is not None:
                    e.c2w = e.c2w @ T

    @abstractmethod
    def read_raw(self, entry: RecordedFrame) -> tuple[np.ndarray, np.ndarray]:
        """Decode one frame.

        Returns:
            (rgb, depth_m): [Hc, Wc, 3] float32 colour in [0, 1] of the raw colour image and
            [Hd, Wd] float32 metres (0 = invalid) of the raw depth image (the colour camera's
            grid when there is no rig). DataError naming the file and frame when it cannot.
        """

    def load(self, i: int) -> Frame:
        e = self.entries[i]
        rgb, depth = self.read_raw(e)
        raw = self.raw_camera
        if self.rig is not None:
            rig = self.rig
            self._check_shape(e, "colour", rgb.shape[:2], rig.color_camera)
            self._check_shape(e, "depth", depth.shape, rig.depth_camera)
            if self.register_depth:
                depth = register_depth(
                    depth, rig.depth_camera, rig.color_camera, rig.depth_to_color
                )
            else:
                rgb, depth = color_to_depth(
                    rgb, depth, rig.depth_camera, rig.color_camera, rig.depth_to_color
                )
        else:
            self._check_shape(e, "depth", depth.shape, raw)
            if rgb.shape[:2] != depth.shape:
                rgb = area_resize(rgb, raw.width, raw.height)
        rgb = np.clip(self._fit(rgb.astype(np.float32, copy=False), "rgb"), 0.0, 1.0)
        depth = self._fit(depth.astype(np.float32, copy=False), "depth").astype(np.float32)
        return Frame(
            index=i,
            timestamp=float(e.timestamp),
            rgb=rgb.astype(np.float32, copy=False),
            depth_m=depth,
            c2w=None if e.c2w is None else np.array(e.c2w, dtype=np.float64),
            source_index=e.source_index,
        )

    def _check_shape(self, e: RecordedFrame, what: str, shape: tuple, cam: Camera) -> None:
        if tuple(shape) != (cam.height, cam.width):
            raise DataError(
                f"{self.path}: {what} of frame {e.source_index} is {shape[1]}x{shape[0]} but the "
                f"recording's calibration says {cam.width}x{cam.height}; the file is inconsistent"
            )


def pair_by_time(
    color_times: list[float], depth_times: list[float], max_diff_s: float
) -> tuple[list[tuple[int, int]], int, int]:
    """Pair colour and depth timestamps (each used once, in order, nearest within
    ``max_diff_s``).

    Returns:
        (pairs of (colour index, depth index), colour frames dropped, depth frames dropped).
    """
    c = np.asarray(color_times, dtype=np.float64)
    d = np.asarray(depth_times, dtype=np.float64)
    pairs: list[tuple[int, int]] = []
    used = np.zeros(d.size, dtype=bool)
    if d.size:
        for i, t in enumerate(c):
            j = int(np.searchsorted(d, t))
            best = None
            for k in (j - 1, j):
                near = 0 <= k < d.size and not used[k] and abs(d[k] - t) <= max_diff_s
                if near and (best is None or abs(d[k] - t) < abs(d[best] - t)):
                    best = k
            if best is not None and (not pairs or best > pairs[-1][1]):
                used[best] = True
                pairs.append((i, best))
    return pairs, c.size - len(pairs), d.size - len(pairs)
