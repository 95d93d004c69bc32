"""ScanNet ``.sens`` streams, read directly (no SensReader export).

The raw stream (ScanNet's ``SensorData.h``, version 4), little-endian::

    uint32 version (4) | uint64 n + n bytes sensor name
    float32[16] intrinsic_color | extrinsic_color | intrinsic_depth | extrinsic_depth (row-major)
    int32 color_compression (jpeg = 2, png = 1, raw = 0) | int32 depth_compression (zlib = 1,
    raw = 0) | uint32 color_width, color_height, depth_width, depth_height
    float32 depth_shift (stored value per metre, 1000) | uint64 frame count
    per frame: float32[16] camera_to_world | uint64 timestamp_color, timestamp_depth (us)
               | uint64 color_bytes, depth_bytes | colour data | depth data (uint16)

Depth (640x480) and colour (1296x968) have their own intrinsics; the extrinsics are each
camera's pose in the rig (identity in ScanNet), so depth -> colour = inv(E_color) @ E_depth.
Per-frame poses (colour camera, -inf rows = invalid) are ground truth.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np

from sgtool.data.recording import RecordedFrame, RecordingSequence, Rig
from sgtool.errors import DataError
from sgtool.geometry.camera import Camera

FORMAT = "sens"
VERSION = 4
_COLOR = {0: "raw", 1: "png", 2: "jpeg"}
_DEPTH = {0: "raw_ushort", 1: "zlib_ushort"}
_FRAME_HEAD = struct.Struct("<16f4Q")  # pose, timestamps, byte counts


def is_sens(path: Path) -> bool:
    path = Path(path)
    if not path.is_file() or path.suffix.lower() != ".sens":
        return False
    try:
        with open(path, "rb") as f:
            return struct.unpack("<I", f.read(4))[0] == VERSION
    except (OSError, struct.error):
        return False


def _camera(K: np.ndarray, w: int, h: int) -> Camera:
    return Camera(w, h, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))


class SensSequence(RecordingSequence):
    format_name = FORMAT

    def __init__(self, path: Path, *, color_codec: str, depth_codec: str, **kwargs):
        self.color_codec, self.depth_codec = color_codec, depth_codec
        super().__init__(path, None, **kwargs)

    def read_raw(self, entry: RecordedFrame) -> tuple[np.ndarray, np.ndarray]:
        offset, nc, nd = entry.key
        with open(self.path, "rb") as f:
            f.seek(offset)
            cdata, ddata = f.read(nc), f.read(nd)
        frame = entry.source_index
        if len(cdata) != nc or len(ddata) != nd:
            raise DataError(f"{self.path}: frame {frame} is cut short; the file is truncated")
        cc, dc = self.rig.color_camera, self.rig.depth_camera
        if self.color_codec == "raw":
            if nc != cc.width * cc.height * 3:
                raise DataError(f"{self.path}: colour of frame {frame} has {nc} bytes, not WxHx3")
            rgb = np.frombuffer(cdata, np.uint8).reshape(cc.height, cc.width, 3)
        else:
            bgr = cv2.imdecode(np.frombuffer(cdata, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise DataError(
                    f"{self.path}: colour of frame {frame} is not a {self.color_codec} image; "
                    "the file is corrupt"
                )
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        try:
            raw = zlib.decompress(ddata) if self.depth_codec == "zlib_ushort" else ddata
        except zlib.error:
            raise DataError(
                f"{self.path}: depth of frame {frame} is not zlib data; the file is corrupt"
            ) from None
        if len(raw) != dc.width * dc.height * 2:
            raise DataError(
                f"{self.path}: depth of frame {frame} holds {len(raw)} bytes, not "
                f"{dc.width}x{dc.height}x2; the file is corrupt"
            )
        depth = np.frombuffer(raw, "<u2").reshape(dc.height, dc.width)
        return rgb.astype(np.float32) / 255.0, depth.astype(np.float32) / np.float32(
            self.depth_scale
        )


def open_sens(path: Path, *, register_depth: bool = True, **options) -> SensSequence:
    """Open a ScanNet ``.sens`` file; ``options`` as :func:`sgtool.data.open_sequence`."""
    path = Path(path)
    size = path.stat().st_size

    def bad(msg: str) -> DataError:
        return DataError(f"{path} has a bad .sens header: {msg}; is it a ScanNet .sens file?")

    with open(path, "rb") as f:
        try:
            (version,) = struct.unpack("<I", f.read(4))
            if version != VERSION:
                raise bad(f"version {version}, expected {VERSION}")
            (n,) = struct.unpack("<Q", f.read(8))
            if n > 4096:
                raise bad(f"sensor name of {n} bytes")
            f.read(n)
            mats = np.array(struct.unpack("<64f", f.read(256)), dtype=np.float64).reshape(4, 4, 4)
            ccomp, dcomp, cw, ch, dw, dh = struct.unpack("<2i4I", f.read(24))
            (shift,) = struct.unpack("<f", f.read(4))
            (count,) = struct.unpack("<Q", f.read(8))
        except struct.error:
            raise bad("it ends inside the header") from None
        if ccomp not in _COLOR:
            raise DataError(f"{path}: colour compression {ccomp} is not supported (raw, png, jpeg)")
        if dcomp not in _DEPTH:
            raise DataError(
                f"{path}: depth compression {dcomp} is not supported (raw or zlib uint16)"
            )
        if not (0 < cw <= 16384 and 0 < ch <= 16384 and 0 < dw <= 16384 and 0 < dh <= 16384):
            raise bad(f"image sizes colour {cw}x{ch}, depth {dw}x{dh}")
        if not shift > 0:
            raise bad(f"depth shift {shift}")
        entries = []
        for k in range(count):
            head = f.read(_FRAME_HEAD.size)
            if len(head) < _FRAME_HEAD.size:
                raise DataError(
                    f"{path} declares {count} frames but ends at frame {k}; the file is truncated"
                )
            vals = _FRAME_HEAD.unpack(head)
            pose = np.array(vals[:16], dtype=np.float64).reshape(4, 4)
            tc, _td, nc, nd = vals[16:]
            offset = f.tell()
            if offset + nc + nd > size:
                raise DataError(
                    f"{path}: frame {k} of {count} runs past the end of the file; it is truncated"
                )
            f.seek(nc + nd, 1)
            entries.append(
                RecordedFrame(
                    timestamp=tc * 1e-6 if tc else k / 30.0,
                    source_index=k,
                    key=(offset, nc, nd),
                    c2w=pose if np.all(np.isfinite(pose)) else None,
                )
            )
    if not entries:
        raise DataError(f"{path} holds no frames")
    K_c, E_c, K_d, E_d = mats
    rig = Rig(
        depth_camera=_camera(K_d, dw, dh),
        color_camera=_camera(K_c, cw, ch),
        depth_to_color=np.linalg.inv(E_c) @ E_d,
    )
    seq = SensSequence(
        path,
        color_codec=_COLOR[ccomp],
        depth_codec=_DEPTH[dcomp],
        entries=entries,
        rig=rig,
        register_depth=register_depth,
        depth_scale=float(shift),
        **options,
    )
    missing = sum(e.c2w is None for e in seq.entries)
    if missing:
        seq.warnings.append(f"{missing} frames have an invalid (-inf) pose")
    return seq
