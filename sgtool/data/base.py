"""A file-backed sequence shared by every format: frame selection, undistortion, resize, crop.

A format module lists its frames as :class:`FrameFiles` and its raw intrinsics; this class
does the rest the same way for all of them:

1. select ``entries[start:stop:stride]``;
2. colour (area interpolation) and labels (nearest) resized to the depth resolution when they
   differ, only for formats that set ``resize_to_depth`` (ScanNet: its colour is 1296x968);
   elsewhere a colour or label image of another size than the depth is an error naming it;
3. undistortion when the raw camera has distortion coefficients: colour bilinear, depth and
   labels nearest-neighbour (no invented depths or classes), same K before and after;
4. downscale by ``downscale`` (:meth:`Camera.scaled`) with :mod:`sgtool.data.resize`: colour
   area interpolation, depth the mean of valid depths per block at integer factors (0 across
   depth edges; nearest otherwise), labels nearest-neighbour with pixel-centre alignment;
5. edge crop (:meth:`Camera.cropped`).

This is the only place frames are resized: SLAM opens its sequence with the run's
``data.start / stride / downscale / crop`` (:func:`sgtool.slam.frames.open_slam_sequence`)
and eval with the run's ``downscale / crop``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from sgtool.data.io import read_depth, read_labels, read_rgb
from sgtool.data.resize import area_resize, downscale_depth, nearest_resize
from sgtool.data.types import IGNORE_LABEL, Frame, Sequence
from sgtool.errors import ConfigError, DataError
from sgtool.geometry.camera import Camera

log = logging.getLogger(__name__)


@dataclass
class FrameFiles:
    """The files and ground truth of one raw frame."""

    rgb: Path
    depth: Path
    timestamp: float
    source_index: int
    c2w: np.ndarray | None = None  # [4, 4] float64
    labels: Path | None = None
    eval_labels: Path | None = None  # exact labels when ``labels`` are noisy supervision


def numbered_entries(
    ids: list[int],
    rgbs: dict[int, Path],
    depths: dict[int, Path],
    poses: list[np.ndarray],
    labels: dict[int, Path],
    fps: float = 30.0,
    eval_labels: dict[int, Path] | None = None,
) -> list[FrameFiles]:
    """Entries of formats whose files are numbered: frame k has pose line k (if present)."""
    return [
        FrameFiles(
            rgb=rgbs[k],
            depth=depths[k],
            timestamp=k / fps,
            source_index=k,
            c2w=poses[k] if k < len(poses) else None,
            labels=labels.get(k),
            eval_labels=(eval_labels or {}).get(k),
        )
        for k in ids
    ]


def check_selection(start: int, stop: int | None, stride: int, downscale: float, crop: int) -> None:
    """Validate frame-range and image options (ConfigError with the fix)."""
    if start < 0:
        raise ConfigError(f"start must be >= 0; got {start}")
    if stop is not None and stop < 0:
        raise ConfigError(f"stop must be >= 0; got {stop}")
    if stride < 1:
        raise ConfigError(f"stride must be >= 1; got {stride}")
    if not downscale > 0:
        raise ConfigError(f"downscale must be > 0 (0.5 halves each side); got {downscale}")
    if crop < 0:
        raise ConfigError(f"crop must be >= 0 pixels; got {crop}")


class FileSequence(Sequence):
    """A sequence of image files with the shared selection/resize/crop pipeline.

    Args:
        path: the dataset folder.
        raw_camera: intrinsics of the raw depth images (with distortion if the images are raw).
        entries: every raw frame, in order.
        depth_scale: stored depth value per metre.
        start, stop, stride: frame range ``entries[start:stop:stride]``.
        downscale: resize factor (0.5 halves each side).
        crop: pixels removed from every border after resizing.
        label_ignore: stored label values meaning "no class".
    """

    #: colour / labels of another size than the depth are resized to it (ScanNet) instead of
    #: being an error naming the file (every other format)
    resize_to_depth: bool = False

    def __init__(
        self,
        path: Path,
        raw_camera: Camera,
        entries: list[FrameFiles],
        depth_scale: float,
        *,
        start: int = 0,
        stop: int | None = None,
        stride: int = 1,
        downscale: float = 1.0,
        crop: int = 0,
        label_ignore: tuple[int, ...] = (),
        name: str | None = None,
    ):
        check_selection(start, stop, stride, downscale, crop)
        self.raw_camera = raw_camera
        self.num_raw_frames = len(entries)
        self.start, self.stop, self.stride = int(start), stop, int(stride)
        self.entries = entries[start:stop:stride]
        self.depth_scale = float(depth_scale)
        self.label_ignore = tuple(label_ignore)
        self.downscale = float(downscale)
        self.crop = int(crop)
        cam = replace(raw_camera, distortion=None)
        self._undistort_maps = None
        if raw_camera.distortion is not None and any(raw_camera.distortion):
            size = (raw_camera.width, raw_camera.height)
            dist = np.array(raw_camera.distortion, dtype=np.float64)
            self._undistort_maps = cv2.initUndistortRectifyMap(
                raw_camera.K, dist, None, raw_camera.K, size, cv2.CV_32FC1
            )
        if downscale != 1.0:
            cam = cam.scaled(downscale)
        if 2 * crop >= min(cam.width, cam.height):
            raise ConfigError(
                f"crop {crop} leaves no image of {cam.width}x{cam.height} pixels; "
                "use a smaller crop"
            )
        cam = cam.cropped(crop)
        super().__init__(Path(path), cam, name=name)
        if not self.entries:
            self.warnings.append(
                f"the frame range start={start} stop={stop} stride={stride} selects no frames "
                f"of {self.num_raw_frames}"
            )

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def has_poses(self) -> bool:
        return any(e.c2w is not None for e in self.entries)

    @property
    def has_labels(self) -> bool:
        return any(e.labels is not None for e in self.entries)

    def _fit(self, img: np.ndarray, kind: str) -> np.ndarray:
        """Undistort, downscale and crop one raw image of the depth resolution."""
        if self._undistort_maps is not None:
            interp = cv2.INTER_LINEAR if kind == "rgb" else cv2.INTER_NEAREST
            src = img if kind == "rgb" else img.astype(np.float32)
            # outside the raw image: black colour, depth 0 (invalid), label -1 (void)
            fill = float(IGNORE_LABEL) if kind == "labels" else 0.0
            img2 = cv2.remap(
                src, *self._undistort_maps, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=fill
            )
            img = img2 if kind == "rgb" else img2.astype(img.dtype)
        w = self.camera.width + 2 * self.crop
        h = self.camera.height + 2 * self.crop
        if kind == "rgb":
            img = area_resize(img, w, h)
        elif kind == "depth":
            img = downscale_depth(img, w, h)
        else:
            img = nearest_resize(img, w, h)
        if self.crop:
            c = self.crop
            img = img[c:-c, c:-c]
        return np.ascontiguousarray(img)

    def _check_size(self, path: Path, what: str, shape: tuple[int, ...]) -> None:
        """A colour / label image whose size differs from the depth's is an error, unless the
        format resizes it (``resize_to_depth``)."""
        if self.resize_to_depth:
            return
        raw = self.raw_camera
        raise DataError(
            f"{what} image {path} is {shape[1]}x{shape[0]} but the depth images (and the "
            f"camera) are {raw.width}x{raw.height}; resize or replace it"
        )

    def read_raw(self, e: FrameFiles) -> tuple[np.ndarray, np.ndarray]:
        """The raw colour [H, W, 3] float32 in [0, 1] and depth [H, W] float32 metres of one
        entry, at the raw camera's resolution (a recording format overrides this to decode
        its frames from the container instead of image files)."""
        raw = self.raw_camera
        depth = read_depth(e.depth, self.depth_scale)
        if depth.shape != (raw.height, raw.width):
            raise DataError(
                f"depth image {e.depth} is {depth.shape[1]}x{depth.shape[0]}; the camera says "
                f"{raw.width}x{raw.height}; fix the intrinsics file or the image"
            )
        rgb = read_rgb(e.rgb)
        if rgb.shape[:2] != depth.shape:
            self._check_size(e.rgb, "colour", rgb.shape[:2])
            rgb = area_resize(rgb, raw.width, raw.height)
        return rgb, depth

    def load(self, i: int) -> Frame:
        e = self.entries[i]
        rgb, depth = self.read_raw(e)
        labels = None if e.labels is None else self._read_labels(e.labels, depth.shape)
        eval_labels = (
            None if e.eval_labels is None else self._read_labels(e.eval_labels, depth.shape)
        )
        rgb = np.clip(self._fit(rgb, "rgb"), 0.0, 1.0).astype(np.float32)
        depth = self._fit(depth, "depth").astype(np.float32)
        return Frame(
            index=i,
            timestamp=float(e.timestamp),
            rgb=rgb,
            depth_m=depth,
            c2w=None if e.c2w is None else np.array(e.c2w, dtype=np.float64),
            labels=labels,
            source_index=e.source_index,
            eval_labels=eval_labels,
        )

    def _read_labels(self, path: Path, shape: tuple[int, int]) -> np.ndarray:
        labels = read_labels(path, self.label_ignore)
        if labels.shape != shape:
            self._check_size(path, "label", labels.shape)
            labels = nearest_resize(labels, self.raw_camera.width, self.raw_camera.height)
        return self._fit(labels, "labels")


def check_counts(folder: Path, n_rgb: int, n_depth: int, what: str = "colour") -> None:
    """Colour/depth count mismatch is a user error naming the folder."""
    if n_rgb != n_depth:
        raise DataError(
            f"{folder} has {n_rgb} {what} images but {n_depth} depth images; "
            "every frame needs both (remove the extra files)"
        )
    if n_rgb == 0:
        raise DataError(f"{folder} holds no frames; check the dataset folder")
