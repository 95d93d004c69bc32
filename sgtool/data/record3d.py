"""Record3D ``.r3d`` files (iPhone / iPad LiDAR), read with ``zipfile`` and LZFSE (extra
``.[phone]``).

Layout (a zip)::

    metadata       JSON: "w", "h" colour size, "dw", "dh" depth size, "K" colour intrinsics
                   (3x3, column-major), "fps", "poses" [[qx, qy, qz, qw, tx, ty, tz], ...]
                   (ARKit camera-to-world, OpenGL camera axes), "frameTimestamps" (optional)
    rgbd/N.jpg     colour frame N
    rgbd/N.depth   LZFSE-compressed float32 [dh, dw] depth in metres (NaN / 0 = invalid)
    rgbd/N.conf    LZFSE-compressed uint8 [dh, dw] ARKit confidence (0 low - 2 high)

Frames are at the depth resolution (colour area-resized to it; the intrinsics scaled). The
ARKit poses become the optional ground truth (``gt poses: device`` in ``sgtool info``), with
OpenCV camera axes; SLAM never uses them as its own poses.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import cv2
import numpy as np

from sgtool.data.recording import RecordedFrame, RecordingSequence
from sgtool.data.streams import StreamRefs, clean_depth, import_extra, opengl_to_opencv
from sgtool.data.tum import quat_to_matrix
from sgtool.errors import DataError
from sgtool.geometry.camera import Camera

FORMAT = "record3d"


def is_record3d(path: Path) -> bool:
    path = Path(path)
    if not path.is_file() or not zipfile.is_zipfile(path):
        return False
    if path.suffix.lower() == ".r3d":
        return True
    try:
        with zipfile.ZipFile(path) as z:
            return "metadata" in z.namelist()
    except (OSError, zipfile.BadZipFile):
        return False


def _not_record3d(path: Path, why: str) -> DataError:
    return DataError(
        f"{path} is not a Record3D file ({why}); export the recording from the Record3D app as .r3d"
    )


def _frame_ids(names: list[str]) -> list[int]:
    ids = []
    for n in names:
        if n.startswith("rgbd/") and n.endswith(".depth"):
            stem = n[len("rgbd/") : -len(".depth")]
            if stem.isdigit():
                ids.append(int(stem))
    return sorted(ids)


class Record3dSequence(RecordingSequence):
    """Frames of a ``.r3d``; the colour (larger than the LiDAR depth) is area-resized to the
    depth by :class:`RecordingSequence`. ``pose_source`` "device": ARKit's poses."""

    format_name = FORMAT
    pose_source: str | None = "device"
    dropped_frames = 0

    def __init__(self, path, camera, entries, *, depth_size, **options):
        super().__init__(path, camera, entries, depth_scale=1.0, **options)
        self.depth_size = depth_size  # (w, h)
        self._zip: zipfile.ZipFile | None = None

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_zip"] = None
        return state

    def _read(self, name: str) -> bytes:
        try:
            if self._zip is None:
                self._zip = zipfile.ZipFile(self.path)
            return self._zip.read(name)
        except KeyError:
            raise DataError(
                f"{self.path}: {name} is missing; the recording is incomplete"
            ) from None
        except (OSError, zipfile.BadZipFile, EOFError) as exc:
            raise DataError(
                f"{self.path}: cannot read {name} ({exc}); the file is corrupt"
            ) from None

    def read_raw(self, entry: RecordedFrame) -> tuple[np.ndarray, np.ndarray]:
        e: StreamRefs = entry.key
        lzfse = import_extra("lzfse", "phone", "lzfse", self.path)
        jpg = np.frombuffer(self._read(e.rgb), np.uint8)
        bgr = cv2.imdecode(jpg, cv2.IMREAD_COLOR)
        if bgr is None:
            raise DataError(f"{self.path}: {e.rgb} is not a readable JPEG")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
        w, h = self.depth_size
        try:
            raw = lzfse.decompress(self._read(e.depth))
        except Exception as exc:  # noqa: BLE001 - the lzfse binding raises its own error types
            raise DataError(f"{self.path}: {e.depth} is not LZFSE data ({exc})") from None
        if len(raw) != w * h * 4:
            raise DataError(
                f"{self.path}: {e.depth} holds {len(raw)} bytes; {w}x{h} float32 depth "
                f"needs {w * h * 4}"
            )
        return rgb, clean_depth(np.frombuffer(raw, np.float32).reshape(h, w))


def open_record3d(path: Path, **options) -> Record3dSequence:
    """Open a Record3D ``.r3d``; ``options`` as :func:`sgtool.data.open_sequence`."""
    path = Path(path)
    if not zipfile.is_zipfile(path):
        raise _not_record3d(path, "not a zip archive")
    import_extra("lzfse", "phone", "lzfse", path)
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
            if "metadata" not in names:
                raise _not_record3d(path, "no metadata entry")
            meta = json.loads(z.read("metadata"))
    except (OSError, zipfile.BadZipFile, ValueError) as exc:
        raise _not_record3d(path, f"unreadable: {exc}") from None
    if not isinstance(meta, dict):
        raise _not_record3d(path, "metadata is not a JSON object")
    try:
        w, h = int(meta["w"]), int(meta["h"])
        dw, dh = int(meta["dw"]), int(meta["dh"])
        K = np.array(meta["K"], dtype=np.float64).reshape(3, 3).T  # stored column-major
        fps = float(meta.get("fps", 30.0)) or 30.0
    except (KeyError, TypeError, ValueError) as exc:
        raise _not_record3d(path, f"metadata lacks or mangles {exc}") from None
    ids = _frame_ids(names)
    if not ids:
        raise _not_record3d(path, "no rgbd/N.depth frames")
    # K is the colour camera's; the frames are at the depth resolution
    fx, fy, cx, cy = (float(K[i, j]) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))
    camera = Camera(w, h, fx, fy, cx, cy).resized(dw, dh)
    poses = meta.get("poses") or []
    stamps = meta.get("frameTimestamps") or []
    warnings = []
    entries = []
    for k in ids:
        c2w = None
        if k < len(poses):
            p = np.array(poses[k], dtype=np.float64)
            if p.shape != (7,) or not np.all(np.isfinite(p)):
                raise DataError(f"{path}: metadata pose {k} is not 7 finite numbers")
            c2w = opengl_to_opencv(quat_to_matrix(p[4:], p[:4]))
        if f"rgbd/{k}.jpg" not in names:
            raise DataError(f"{path}: frame {k} has depth but no rgbd/{k}.jpg")
        entries.append(
            RecordedFrame(
                timestamp=float(stamps[k]) if k < len(stamps) else k / fps,
                source_index=k,
                key=StreamRefs(
                    f"rgbd/{k}.jpg",
                    f"rgbd/{k}.depth",
                    f"{path}:rgbd/{k}.jpg",
                    f"{path}:rgbd/{k}.depth",
                ),  # fmt: skip
                c2w=c2w,
            )
        )
    if not poses:
        warnings.append("the metadata holds no ARKit poses; the sequence has no ground truth")
    seq = Record3dSequence(path, camera, entries, depth_size=(dw, dh), **options)
    if not poses:
        seq.pose_source = None
    seq.warnings = warnings + seq.warnings
    return seq
