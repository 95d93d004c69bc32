"""Stray Scanner folders (iPhone / iPad LiDAR); the video is decoded with OpenCV (no extra).

Layout::

    SEQ/rgb.mp4            colour video, one video frame per depth frame
    SEQ/depth/NNNNNN.png   uint16 depth in millimetres (256x192 on current devices)
    SEQ/confidence/        uint8 ARKit confidence per depth pixel (0 low - 2 high), not used
    SEQ/camera_matrix.csv  3x3 colour intrinsics, comma-separated rows
    SEQ/odometry.csv       header, then "timestamp, frame, x, y, z, qx, qy, qz, qw": ARKit
                           camera-to-world with OpenGL camera axes

Frames are at the depth resolution (colour area-resized, intrinsics scaled); the ARKit poses
become the optional ground truth (``gt poses: device``), with OpenCV camera axes.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from sgtool.data.folder import _images
from sgtool.data.io import read_depth
from sgtool.data.recording import RecordedFrame, RecordingSequence
from sgtool.data.streams import StreamRefs, clean_depth, opengl_to_opencv
from sgtool.data.tum import quat_to_matrix
from sgtool.errors import DataError
from sgtool.geometry.camera import Camera

FORMAT = "stray"
DEPTH_SCALE = 1000.0


def is_stray(path: Path) -> bool:
    path = Path(path)
    return (
        (path / "rgb.mp4").is_file()
        and (path / "depth").is_dir()
        and (path / "camera_matrix.csv").is_file()
    )


def read_camera_matrix(path: Path) -> np.ndarray:
    try:
        K = np.loadtxt(path, delimiter=",", dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise DataError(f"cannot read {path} ({exc}); expected 3 rows of 3 numbers") from None
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DataError(f"{path} does not hold a 3x3 intrinsic matrix; expected 3 rows of 3")
    return K


def read_odometry(path: Path) -> dict[int, tuple[float, np.ndarray]]:
    """frame -> (timestamp s, c2w [4, 4] with OpenCV camera axes)."""
    out: dict[int, tuple[float, np.ndarray]] = {}
    lines = path.read_text(errors="replace").splitlines()
    for lineno, line in enumerate(lines[1:], 2):
        if not line.strip():
            continue
        try:
            v = [float(x) for x in line.split(",")]
        except ValueError:
            raise DataError(f"{path} line {lineno} holds a non-number; fix or remove it") from None
        if len(v) != 9 or not np.all(np.isfinite(v)):
            raise DataError(
                f"{path} line {lineno} has {len(v)} values; expected 9 finite numbers "
                "(timestamp, frame, x, y, z, qx, qy, qz, qw)"
            )
        c2w = opengl_to_opencv(quat_to_matrix(np.array(v[2:5]), np.array(v[5:9])))
        out[int(v[1])] = (v[0], c2w)
    return out


class StraySequence(RecordingSequence):
    """Frames of a Stray Scanner folder (colour area-resized to the depth by
    :class:`RecordingSequence`); ``pose_source`` "device": ARKit's poses."""

    format_name = FORMAT
    pose_source: str | None = "device"
    dropped_frames = 0

    def __init__(self, path, camera, entries, **options):
        super().__init__(path, camera, entries, depth_scale=DEPTH_SCALE, **options)
        self._video: cv2.VideoCapture | None = None
        self._next = 0  # index of the frame the open video reads next

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_video"], state["_next"] = None, 0
        return state

    def _video_frame(self, k: int) -> np.ndarray:
        """Video frame ``k`` (decoded in order: a frame before the last one reopens it)."""
        video = self.path / "rgb.mp4"
        if self._video is None or k < self._next:
            if self._video is not None:
                self._video.release()
            self._video = cv2.VideoCapture(str(video))
            self._next = 0
            if not self._video.isOpened():
                raise DataError(f"cannot open {video}; the video is corrupt or not mp4")
        while self._next < k:
            if not self._video.grab():
                break
            self._next += 1
        ok, bgr = self._video.read()
        if not ok or bgr is None:
            raise DataError(f"{video} has no frame {k}; the video is shorter than depth/")
        self._next += 1
        return bgr

    def read_raw(self, entry: RecordedFrame) -> tuple[np.ndarray, np.ndarray]:
        e: StreamRefs = entry.key
        bgr = self._video_frame(e.rgb)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
        return rgb, clean_depth(read_depth(e.depth, DEPTH_SCALE))


def _video_size(path: Path) -> tuple[int, int, float]:
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise DataError(f"cannot open {path}; the video is corrupt or not mp4")
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = float(cap.get(cv2.CAP_PROP_FPS)) or 60.0
    finally:
        cap.release()
    if w <= 0 or h <= 0:
        raise DataError(f"{path} has no video frames")
    return w, h, fps


def open_stray(path: Path, **options) -> StraySequence:
    """Open a Stray Scanner folder; ``options`` as :func:`sgtool.data.open_sequence`."""
    path = Path(path)
    depths = _images(path / "depth", (".png",))
    if not depths:
        raise DataError(f"{path / 'depth'} holds no depth PNGs; check the Stray Scanner folder")
    K = read_camera_matrix(path / "camera_matrix.csv")
    w, h, fps = _video_size(path / "rgb.mp4")
    d0 = read_depth(depths[0], DEPTH_SCALE)
    dh, dw = d0.shape
    fx, fy, cx, cy = (float(K[i, j]) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))
    camera = Camera(w, h, fx, fy, cx, cy).resized(dw, dh)
    odo_file = path / "odometry.csv"
    odo = read_odometry(odo_file) if odo_file.is_file() else {}
    warnings = [] if odo else ["no odometry.csv; the sequence has no ground-truth poses"]
    entries = []
    for k, d in enumerate(depths):
        t, c2w = odo.get(k, (k / fps, None))
        entries.append(
            RecordedFrame(
                timestamp=float(t), source_index=k, c2w=c2w,
                key=StreamRefs(k, d, f"{path / 'rgb.mp4'}#{k}", str(d)),
            )
        )  # fmt: skip
    seq = StraySequence(path, camera, entries, **options)
    if not odo:
        seq.pose_source = None
    seq.warnings = warnings + seq.warnings
    return seq
