"""Azure Kinect and Orbbec Femto recordings (``.mkv``, as ``k4arecorder`` writes them).

Read with PyAV (``pip install 'sgtool[mkv]'``), no vendor SDK:

* the ``COLOR`` track: MJPEG, NV12, YUY2 or BGRA (``K4A_COLOR_MODE`` names which);
* the ``DEPTH`` track: 16-bit millimetres (``b16g``: big-endian greyscale), in the depth
  camera's frame, not registered to colour;
* the ``calibration.json`` attachment: both cameras' Brown-Conrady intrinsics (the SDK's
  "raw" form: unitised, for the full sensor) and the depth-to-colour extrinsic.

The intrinsics of the recorded resolutions follow the SDK's mode-specific conversion
(``mode_specific_calibration.c``): ``c = c_unit * binned - crop - 0.5``, ``f = f_unit * binned``,
with a table entry per depth mode and colour resolution. Colour and depth packets of one capture
share a timestamp; they are paired by nearest timestamp within half a frame interval.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np

from sgtool.data.recording import RecordedFrame, RecordingSequence, Rig, missing_extra, pair_by_time
from sgtool.errors import DataError
from sgtool.geometry.camera import Camera

log = logging.getLogger(__name__)

FORMAT = "mkv"
_EBML_MAGIC = b"\x1a\x45\xdf\xa3"

#: depth (width, height) -> (calibration image binned resolution, crop offset)
DEPTH_MODES = {
    (320, 288): ((512, 512), (96, 90)),  # NFOV 2x2 binned
    (640, 576): ((1024, 1024), (192, 180)),  # NFOV unbinned
    (512, 512): ((512, 512), (0, 0)),  # WFOV 2x2 binned
    (1024, 1024): ((1024, 1024), (0, 0)),  # WFOV unbinned, passive IR
}
#: colour (width, height) -> (binned resolution, crop offset), for a 4:3 raw calibration
COLOR_MODES = {
    (1280, 720): ((1280, 960), (0, 120)),
    (1920, 1080): ((1920, 1440), (0, 180)),
    (2560, 1440): ((2560, 1920), (0, 240)),
    (2048, 1536): ((2048, 1536), (0, 0)),
    (3840, 2160): ((3840, 2880), (0, 360)),
    (4096, 3072): ((4096, 3072), (0, 0)),
}
#: 16:9 (legacy) raw colour calibrations are first converted to 4:3 with this
#: (binned, crop, output); ``mode_specific_calibration.c``
_LEGACY_COLOR = ((4096, 2304), (0, -384), (4096, 3072))
COLOR_CODECS = ("MJPG", "NV12", "YUY2", "BGRA")


def is_mkv(path: Path) -> bool:
    path = Path(path)
    if not path.is_file():
        return False
    try:
        with open(path, "rb") as f:
            head = f.read(64)
    except OSError:
        return False
    return head.startswith(_EBML_MAGIC) and b"matroska" in head


def _vint(data: bytes, pos: int) -> tuple[int, int, bool]:
    """An EBML variable-size integer at ``pos`` -> (value, length, all ones = "unknown")."""
    first = data[pos]
    length = 1
    while length <= 8 and not first & (0x80 >> (length - 1)):
        length += 1
    if length > 8 or pos + length > len(data):
        raise ValueError("bad EBML size")
    value = first & (0xFF >> length)
    for b in data[pos + 1 : pos + length]:
        value = (value << 8) | b
    return value, length, value == (1 << (7 * length)) - 1


def check_complete(path: Path) -> None:
    """DataError when the Matroska segment is declared longer than the file (cut short).

    A recording whose writer was killed declares an unknown size; its last frame is then
    checked packet by packet instead.
    """
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(4096)
    try:
        hsize, hlen, _ = _vint(head, 4)  # the EBML header element
        pos = 4 + hlen + hsize
        if head[pos : pos + 4] != b"\x18\x53\x80\x67":
            raise ValueError("no Segment element")
        seg, slen, unknown = _vint(head, pos + 4)
    except (ValueError, IndexError):
        raise DataError(f"{path} is not a Matroska recording (its header is malformed)") from None
    end = pos + 4 + slen + seg
    if not unknown and end > size:
        raise DataError(
            f"{path} is truncated: its header declares {end} bytes, the file has {size}; "
            "copy the recording again"
        )


def _raw_camera(cal: dict, location: str, path: Path) -> dict:
    for cam in cal.get("Cameras", []):
        if cam.get("Location") == location:
            return cam
    raise DataError(f"{path}: calibration.json has no camera {location}; is it a K4A recording?")


def _intrinsics(
    raw: dict, size: tuple[int, int], modes: dict, path: Path, what: str, legacy: bool = False
) -> Camera:
    """Pixel intrinsics of one recorded resolution from a raw (unitised) K4A calibration."""
    try:
        p = [float(x) for x in raw["Intrinsics"]["ModelParameters"]]
        model = raw["Intrinsics"].get("ModelType", "")
        sensor = (int(raw["SensorWidth"]), int(raw["SensorHeight"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(
            f"{path}: {what} calibration lacks {exc}; the attachment is corrupt"
        ) from None
    if "BrownConrady" not in model and "Rational6KT" not in model:
        raise DataError(
            f"{path}: {what} lens model {model!r} is not supported; expected Brown-Conrady"
        )
    p += [0.0] * (14 - len(p))
    cx, cy, fx, fy, k1, k2, k3, k4, k5, k6, codx, cody, p2, p1 = p[:14]
    if codx or cody:
        raise DataError(
            f"{path}: {what} calibration has a distortion centre offset ({codx}, {cody}); "
            "sgtool supports the OpenCV model (offset 0)"
        )
    if legacy and sensor[0] * 9 // 16 == sensor[1]:
        (bw, bh), (ox, oy), (w, h) = _LEGACY_COLOR
        cx, cy = (cx * bw - ox) / w, (cy * bh - oy) / h
        fx, fy = fx * bw / w, fy * bh / h
    if size not in modes:
        raise DataError(
            f"{path}: {what} resolution {size[0]}x{size[1]} is not an Azure Kinect / Femto "
            f"mode ({', '.join(f'{a}x{b}' for a, b in modes)})"
        )
    (bw, bh), (ox, oy) = modes[size]
    return Camera(
        width=size[0],
        height=size[1],
        fx=fx * bw,
        fy=fy * bh,
        cx=cx * bw - ox - 0.5,
        cy=cy * bh - oy - 0.5,
        distortion=(k1, k2, p1, p2, k3, k4, k5, k6),
    )


def _pose(raw: dict, path: Path) -> np.ndarray:
    """A camera's Rt (depth camera -> this camera), [4, 4] metres."""
    try:
        R = np.array(raw["Rt"]["Rotation"], dtype=np.float64).reshape(3, 3)
        t = np.array(raw["Rt"]["Translation"], dtype=np.float64).reshape(3)
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"{path}: calibration Rt is malformed ({exc})") from None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def parse_calibration(
    text: bytes | str, depth_size: tuple[int, int], color_size: tuple[int, int], path: Path
) -> Rig:
    """The :class:`Rig` of a K4A ``calibration.json`` for the recorded resolutions."""
    try:
        info = json.loads(text)["CalibrationInformation"]
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{path}: calibration.json is not K4A calibration JSON ({exc})") from None
    depth_raw = _raw_camera(info, "CALIBRATION_CameraLocationD0", path)
    color_raw = _raw_camera(info, "CALIBRATION_CameraLocationPV0", path)
    depth = _intrinsics(depth_raw, depth_size, DEPTH_MODES, path, "depth")
    color = _intrinsics(color_raw, color_size, COLOR_MODES, path, "colour", legacy=True)
    # each camera's Rt maps the reference (depth) frame into that camera
    T = _pose(color_raw, path) @ np.linalg.inv(_pose(depth_raw, path))
    return Rig(depth_camera=depth, color_camera=color, depth_to_color=T)


def _track(container, title: str):
    for s in container.streams:
        if s.type == "video" and (s.metadata.get("title") or "").upper() == title:
            return s
    return None


def _color_codec(stream) -> str:
    """MJPG, NV12, YUY2 or BGRA, or the name of an unsupported codec."""
    name = stream.codec_context.name
    if name == "mjpeg":
        return "MJPG"
    if name != "rawvideo":
        return name
    mode = (stream.metadata.get("K4A_COLOR_MODE") or "").upper()
    for c in COLOR_CODECS[1:]:
        if mode.startswith(c):
            return c
    tag = (stream.codec_context.codec_tag or "").upper()
    fmt = stream.codec_context.format
    return tag if tag in COLOR_CODECS else f"raw {fmt.name if fmt else tag!r}"


class MkvSequence(RecordingSequence):
    format_name = FORMAT

    def __init__(self, path: Path, *, rig: Rig, codec: str, entries, **options):
        self.codec = codec
        self._container = None
        self._pending: dict[tuple[int, int], bytes] = {}
        self._iter = None
        self._last_pts = -1
        self._scanned_from = 0
        self.entries_first_pts = min(min(e.key) for e in entries) if entries else 0
        super().__init__(path, None, entries, rig=rig, **options)

    def __getstate__(self):  # picklable for batch workers: the open file is not
        d = self.__dict__.copy()
        d["_container"], d["_iter"], d["_pending"], d["_last_pts"] = None, None, {}, -1
        return d

    def _open(self):
        import av

        if self._container is None:
            self._container = av.open(str(self.path))
        return self._container

    def _packets(self, key: tuple[int, int]) -> tuple[bytes, bytes]:
        """Colour and depth packet bytes at presentation times ``key`` (stream time base)."""
        pc, pd = key
        first = min(pc, pd)
        tb = float(_track(self._open(), "DEPTH").time_base)
        if self._iter is None or first <= self._last_pts or (first - self._last_pts) * tb > 2.0:
            self._restart(first)
        found = self._scan(key)
        if not found and self._scanned_from > 0:
            self._restart(0)  # the seek overshot: read from the start
            found = self._scan(key)
        if not found:
            self._iter = None
            raise DataError(
                f"{self.path}: the frame at {pc * tb:.3f} s is missing from the file; it is "
                "truncated"
            )
        color, depth = _track(self._open(), "COLOR"), _track(self._open(), "DEPTH")
        out = self._pending[(color.index, pc)], self._pending[(depth.index, pd)]
        self._pending = {k: v for k, v in self._pending.items() if k[1] > max(pc, pd)}
        self._last_pts = max(pc, pd)
        return out

    def _restart(self, target: int) -> None:
        """Position the demuxer at or before stream time ``target``."""
        c = self._open()
        color, depth = _track(c, "COLOR"), _track(c, "DEPTH")
        self._pending.clear()
        self._last_pts = -1
        # a capture's colour packet may precede its depth packet: seek half a second early
        margin = int(0.5 / float(depth.time_base))
        start = target - margin
        self._scanned_from = max(start, 0)
        if start <= self.entries_first_pts:
            self._scanned_from = 0
            c.seek(0, stream=color, backward=True, any_frame=True)
        else:
            c.seek(start, stream=color, backward=True, any_frame=True)
        self._iter = c.demux(color, depth)

    def _scan(self, key: tuple[int, int]) -> bool:
        """Demux forward until both packets of ``key`` are pending; False if the file ends."""
        import av

        c = self._open()
        color, depth = _track(c, "COLOR"), _track(c, "DEPTH")
        want = {(color.index, key[0]), (depth.index, key[1])}
        first = min(key)
        try:
            while not want <= self._pending.keys():
                p = next(self._iter, None)
                if p is None:
                    return False
                if p.size == 0 or p.pts is None or p.pts < first:
                    continue
                self._pending[(p.stream.index, int(p.pts))] = bytes(p)
                if p.pts > max(key) + int(1.0 / float(depth.time_base)):
                    return False  # a second past the frame and it has not shown up
        except av.error.FFmpegError as exc:
            raise DataError(
                f"{self.path}: cannot read the packets at {key[0]} ({exc}); the file is "
                "truncated or corrupt"
            ) from None
        return True

    def read_raw(self, entry: RecordedFrame) -> tuple[np.ndarray, np.ndarray]:
        cbytes, dbytes = self._packets(entry.key)
        frame = entry.source_index
        dc, cc = self.rig.depth_camera, self.rig.color_camera
        if len(dbytes) != dc.width * dc.height * 2:
            raise DataError(
                f"{self.path}: depth frame {frame} holds {len(dbytes)} bytes, not "
                f"{dc.width}x{dc.height}x2; the file is truncated or corrupt"
            )
        depth = np.frombuffer(dbytes, dtype=">u2").reshape(dc.height, dc.width)
        depth_m = depth.astype(np.float32) / np.float32(1000.0)
        rgb = self._decode_color(cbytes, frame, cc)
        return rgb, depth_m

    def _decode_color(self, data: bytes, frame: int, cam: Camera) -> np.ndarray:
        w, h = cam.width, cam.height
        buf = np.frombuffer(data, dtype=np.uint8)
        expect = {"NV12": w * h * 3 // 2, "YUY2": w * h * 2, "BGRA": w * h * 4}.get(self.codec)
        if expect is not None and buf.size != expect:
            raise DataError(
                f"{self.path}: colour frame {frame} holds {buf.size} bytes, not {expect} "
                f"({self.codec} {w}x{h}); the file is truncated or corrupt"
            )
        if self.codec == "MJPG":
            bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
            if bgr is None or bgr.shape[:2] != (h, w):
                raise DataError(
                    f"{self.path}: colour frame {frame} is not a {w}x{h} JPEG; the file is "
                    "truncated or corrupt"
                )
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        elif self.codec == "NV12":
            rgb = cv2.cvtColor(buf.reshape(h * 3 // 2, w), cv2.COLOR_YUV2RGB_NV12)
        elif self.codec == "YUY2":
            rgb = cv2.cvtColor(buf.reshape(h, w, 2), cv2.COLOR_YUV2RGB_YUY2)
        else:  # BGRA
            rgb = cv2.cvtColor(buf.reshape(h, w, 4), cv2.COLOR_BGRA2RGB)
        return rgb.astype(np.float32) / np.float32(255.0)


def open_mkv(path: Path, *, register_depth: bool = True, **options) -> MkvSequence:
    """Open an Azure Kinect / Orbbec Femto ``.mkv``; ``options`` as
    :func:`sgtool.data.open_sequence`."""
    path = Path(path)
    try:
        import av
    except ImportError:
        raise missing_extra(path, "Azure Kinect / Orbbec .mkv", "mkv", "av") from None
    check_complete(path)
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError) as exc:
        raise DataError(
            f"cannot open {path} ({exc}); the file is truncated or not a Matroska recording"
        ) from None
    try:
        color, depth = _track(container, "COLOR"), _track(container, "DEPTH")
        if depth is None or color is None:
            tracks = [s.metadata.get("title") for s in container.streams if s.type == "video"]
            raise DataError(
                f"{path} has no {'DEPTH' if depth is None else 'COLOR'} track (video tracks: "
                f"{tracks}); record with colour and depth on (k4arecorder -c 720p -d NFOV_UNBINNED)"
            )
        codec = _color_codec(color)
        if codec not in COLOR_CODECS:
            raise DataError(
                f"{path}: colour codec {codec!r} is not supported; record the colour as "
                "MJPEG, NV12, YUY2 or BGRA"
            )
        dtag = (depth.codec_context.codec_tag or "").lower()
        if dtag != "b16g":
            raise DataError(
                f"{path}: depth track codec {dtag or depth.codec_context.name!r} is not "
                "supported; expected 16-bit millimetres (b16g)"
            )
        cal = None
        for s in container.streams:
            if s.type == "attachment" and (
                s.metadata.get("filename") == "calibration.json"
                or s.metadata.get("K4A_CALIBRATION_FILE")
            ):
                cal = bytes(s.data)
        if cal is None:
            raise DataError(
                f"{path} has no calibration.json attachment; it is not a K4A recording "
                "(or was re-muxed without attachments)"
            )
        rig = parse_calibration(
            cal,
            (depth.codec_context.width, depth.codec_context.height),
            (color.codec_context.width, color.codec_context.height),
            path,
        )
        times = {color.index: [], depth.index: []}
        dw, dh = depth.codec_context.width, depth.codec_context.height
        cw, ch = color.codec_context.width, color.codec_context.height
        sizes = {
            depth.index: dw * dh * 2,
            color.index: {"NV12": cw * ch * 3 // 2, "YUY2": cw * ch * 2, "BGRA": cw * ch * 4}.get(
                codec
            ),
        }
        n = 0
        try:
            for p in container.demux(color, depth):
                if p.size == 0 or p.pts is None:
                    continue
                k = len(times[p.stream.index])
                what = "depth" if p.stream.index == depth.index else "colour"
                want = sizes[p.stream.index]
                if p.is_corrupt or (want is not None and p.size != want):
                    raise DataError(
                        f"{path}: {what} frame {k} holds {p.size} bytes"
                        + (f", not {want}" if want else " and is marked corrupt")
                        + "; the file is truncated or corrupt"
                    )
                n += 1
                times[p.stream.index].append(int(p.pts))
        except av.error.FFmpegError as exc:
            raise DataError(
                f"{path}: reading packet {n} failed ({exc}); the file is truncated or corrupt"
            ) from None
        rate = depth.average_rate or depth.guessed_rate
        fps = float(rate) if rate else 30.0
        tb = float(depth.time_base)
        cts, dts = sorted(times[color.index]), sorted(times[depth.index])
    finally:
        container.close()
    pairs, drop_c, drop_d = pair_by_time(
        [t * tb for t in cts], [t * tb for t in dts], 0.5 / max(fps, 1e-3)
    )
    if not pairs:
        raise DataError(
            f"{path} has {len(cts)} colour and {len(dts)} depth frames but none pair up in "
            "time; the recording holds no RGB-D frames"
        )
    entries = [
        RecordedFrame(timestamp=cts[ci] * tb, source_index=k, key=(cts[ci], dts[di]))
        for k, (ci, di) in enumerate(pairs)
    ]
    seq = MkvSequence(
        path, rig=rig, codec=codec, entries=entries, register_depth=register_depth, **options
    )
    if drop_c or drop_d:
        seq.warnings.insert(
            0,
            f"{drop_c} colour and {drop_d} depth frames have no partner within half a frame "
            "interval and were dropped",
        )
    seq.warnings.insert(0, "no ground-truth poses (an Azure Kinect recording has none)")
    return seq
