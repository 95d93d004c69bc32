"""Writers of small recordings for the reader tests, each with the format's own writer.

* :func:`write_k4a_mkv`: an Azure Kinect ``.mkv`` written with PyAV (COLOR, DEPTH tracks and the
  ``calibration.json`` attachment, as ``k4arecorder`` lays them out).
"""

from __future__ import annotations

import json
import struct
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from sgtool.data.mkv import COLOR_MODES, DEPTH_MODES
from sgtool.geometry.camera import Camera

_US = Fraction(1, 1_000_000)


def k4a_calibration(depth: Camera, color: Camera, depth_to_color: np.ndarray) -> dict:
    """A K4A raw ``calibration.json`` whose mode-specific intrinsics are ``depth`` / ``color``
    (the inverse of :func:`sgtool.data.mkv.parse_calibration`)."""

    def camera(cam: Camera, modes: dict, location: str, sensor: tuple[int, int], rt: np.ndarray):
        (bw, bh), (ox, oy) = modes[(cam.width, cam.height)]
        k1, k2, p1, p2, k3, k4, k5, k6 = (tuple(cam.distortion or ()) + (0.0,) * 8)[:8]
        params = [
            (cam.cx + 0.5 + ox) / bw, (cam.cy + 0.5 + oy) / bh, cam.fx / bw, cam.fy / bh,
            k1, k2, k3, k4, k5, k6, 0.0, 0.0, p2, p1,
        ]  # fmt: skip
        return {
            "Intrinsics": {
                "ModelParameterCount": 14,
                "ModelParameters": params,
                "ModelType": "CALIBRATION_LensDistortionModelBrownConrady",
            },
            "Location": location,
            "MetricRadius": 1.74,
            "Rt": {"Rotation": rt[:3, :3].ravel().tolist(), "Translation": rt[:3, 3].tolist()},
            "SensorHeight": sensor[1],
            "SensorWidth": sensor[0],
        }

    return {
        "CalibrationInformation": {
            "Cameras": [
                camera(depth, DEPTH_MODES, "CALIBRATION_CameraLocationD0", (1024, 1024), np.eye(4)),
                camera(
                    color,
                    COLOR_MODES,
                    "CALIBRATION_CameraLocationPV0",
                    (4096, 3072),
                    np.asarray(depth_to_color),
                ),
            ]  # fmt: skip
        }
    }


_PIX_FMT = {"MJPG": "yuvj420p", "NV12": "nv12", "YUY2": "yuyv422", "BGRA": "bgra"}


def write_k4a_mkv(
    path: Path,
    colors: list[np.ndarray],
    depths: list[np.ndarray],
    depth_camera: Camera,
    color_camera: Camera,
    depth_to_color: np.ndarray,
    *,
    codec: str = "MJPG",
    fps: int = 5,
    color_times_us: list[int] | None = None,
    depth_times_us: list[int] | None = None,
    calibration: bool = True,
    color_mode: str | None = None,
) -> Path:
    """Write an Azure Kinect-layout ``.mkv`` with PyAV.

    Args:
        colors: [Hc, Wc, 3] uint8 RGB frames; depths: [Hd, Wd] uint16 millimetres.
        codec: the COLOR track's codec, MJPG (encoded by FFmpeg's MJPEG encoder), NV12, YUY2
            or BGRA (raw), or any other FFmpeg encoder's name (e.g. mpeg4, for an unsupported
            codec).
        color_times_us / depth_times_us: packet times (default frame k at k / fps).
        calibration: attach ``calibration.json``.
        color_mode: the ``K4A_COLOR_MODE`` tag (default ``<codec>_<height>P``).
    """
    import av

    ct = color_times_us or [round(k * 1e6 / fps) for k in range(len(colors))]
    dt = depth_times_us or [round(k * 1e6 / fps) for k in range(len(depths))]
    out = av.open(str(path), "w", format="matroska", options={"allow_raw_vfw": "1"})
    name = {"MJPG": "mjpeg"}.get(codec, "rawvideo" if codec in _PIX_FMT else codec)
    cs = out.add_stream(name, rate=fps)
    cs.width, cs.height = color_camera.width, color_camera.height
    cs.pix_fmt = _PIX_FMT.get(codec, "yuv420p")
    cs.metadata["title"] = "COLOR"
    cs.metadata["K4A_COLOR_MODE"] = color_mode or f"{codec}_{color_camera.height}P"
    if codec == "MJPG":
        cs.codec_context.qmax = 2  # near-lossless, so read-back is checked tightly
    ds = out.add_stream("rawvideo", rate=fps)
    ds.width, ds.height = depth_camera.width, depth_camera.height
    ds.pix_fmt = "gray16be"
    ds.metadata["title"] = "DEPTH"
    ds.metadata["K4A_DEPTH_MODE"] = "NFOV_2X2BINNED"
    for s in (cs, ds):
        s.time_base = _US
    if calibration:
        cal = k4a_calibration(depth_camera, color_camera, depth_to_color)
        out.add_attachment("calibration.json", "application/octet-stream", json.dumps(cal).encode())
    events = [(t, 0, k) for k, t in enumerate(ct)] + [(t, 1, k) for k, t in enumerate(dt)]
    for t, which, k in sorted(events):
        if which == 0:
            f = av.VideoFrame.from_ndarray(colors[k], format="rgb24").reformat(format=cs.pix_fmt)
            stream = cs
        else:
            f = av.VideoFrame.from_ndarray(depths[k].astype(np.uint16), format="gray16be")
            stream = ds
        f.pts, f.time_base = t, _US
        for p in stream.encode(f):
            out.mux(p)
    for s in (cs, ds):
        for p in s.encode():
            out.mux(p)
    out.close()
    # FFmpeg's Matroska muxer writes raw video with no FOURCC; k4arecorder tags the depth
    # track b16g (16-bit big-endian grey): set it in the BITMAPINFOHEADER
    data = bytearray(Path(path).read_bytes())
    k = data.find(struct.pack("<Ii", 40, depth_camera.width))
    assert k >= 0, "no BITMAPINFOHEADER of the depth track"
    data[k + 16 : k + 20] = b"b16g"
    Path(path).write_bytes(bytes(data))
    return Path(path)


def textured(h: int, w: int, seed: int = 0) -> np.ndarray:
    """[h, w, 3] uint8 smooth random texture (low-pass noise, so chroma subsampling and JPEG
    change it little)."""
    rng = np.random.default_rng(seed)
    small = rng.uniform(0, 255, size=(max(h // 16, 2), max(w // 16, 2), 3)).astype(np.float32)
    return np.clip(cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC), 0, 255).astype(
        np.uint8
    )


def write_sens(
    path: Path,
    frames: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]],
    color_K: np.ndarray,
    depth_K: np.ndarray,
    *,
    color_extrinsic: np.ndarray | None = None,
    depth_extrinsic: np.ndarray | None = None,
    color_compression: int = 1,
    depth_compression: int = 1,
    depth_shift: float = 1000.0,
    version: int = 4,
    timestamps_us: list[int] | None = None,
) -> Path:
    """Write a ScanNet ``.sens`` with ``struct`` (the layout of ScanNet's SensorData.h).

    Args:
        frames: (rgb uint8 [Hc, Wc, 3], depth uint16 [Hd, Wd], c2w [4, 4] or None = invalid).
        color_K, depth_K: [3, 3] intrinsics.
        color_compression: 0 raw, 1 png, 2 jpeg; depth_compression: 0 raw, 1 zlib.
    """
    import zlib

    def mat4(m: np.ndarray | None) -> bytes:
        full = np.eye(4)
        if m is not None:
            m = np.asarray(m, dtype=np.float64)
            full[: m.shape[0], : m.shape[1]] = m
        return struct.pack("<16f", *full.ravel())

    ch, cw = frames[0][0].shape[:2]
    dh, dw = frames[0][1].shape
    name = b"StructureSensor"
    out = [struct.pack("<IQ", version, len(name)), name]
    out += [mat4(color_K), mat4(color_extrinsic), mat4(depth_K), mat4(depth_extrinsic)]
    out += [struct.pack("<2i4I", color_compression, depth_compression, cw, ch, dw, dh)]
    out += [struct.pack("<fQ", depth_shift, len(frames))]
    for k, (rgb, depth, c2w) in enumerate(frames):
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        if color_compression == 0:
            cdata = rgb.tobytes()
        else:
            cdata = cv2.imencode(".png" if color_compression == 1 else ".jpg", bgr)[1].tobytes()
        raw = depth.astype("<u2").tobytes()
        ddata = zlib.compress(raw) if depth_compression == 1 else raw
        pose = np.full((4, 4), -np.inf) if c2w is None else c2w
        t = timestamps_us[k] if timestamps_us else 0
        out += [struct.pack("<16f", *np.asarray(pose).ravel()), struct.pack("<4Q", t, t,
                len(cdata), len(ddata)), cdata, ddata]  # fmt: skip
    Path(path).write_bytes(b"".join(out))
    return Path(path)


GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def write_nerfstudio(
    root: Path, frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]], cam: dict
) -> Path:
    """A nerfstudio folder: images/, depth/ (16-bit mm) and transforms.json whose
    transform_matrix is the OpenGL-axes camera-to-world of each (OpenCV) c2w."""
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    entries = []
    for k, (rgb, depth, c2w) in enumerate(frames):
        cv2.imwrite(
            str(root / "images" / f"frame_{k:05d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        )
        cv2.imwrite(str(root / "depth" / f"frame_{k:05d}.png"), depth)
        entries.append({
            "file_path": f"images/frame_{k:05d}.png",
            "depth_file_path": f"depth/frame_{k:05d}.png",
            "transform_matrix": (np.asarray(c2w) @ GL_FROM_CV).tolist(),
        })  # fmt: skip
    (root / "transforms.json").write_text(json.dumps({**cam, "frames": entries}))
    return root


def write_redwood(
    root: Path, frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]], K: np.ndarray | None
) -> Path:
    """A Redwood folder: <name>-color/*.jpg... here PNG, <name>-depth-clean/*.png, a
    trajectory.log and (when K is given) Open3D's camera_intrinsic.json."""
    (root / "scene-color").mkdir(parents=True)
    (root / "scene-depth-clean").mkdir()
    lines = []
    for k, (rgb, depth, c2w) in enumerate(frames):
        cv2.imwrite(
            str(root / "scene-color" / f"{k:05d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        )
        cv2.imwrite(str(root / "scene-depth-clean" / f"{k:05d}.png"), depth)
        lines.append(f"{k} {k} {k}")
        lines += [" ".join(f"{x:.12g}" for x in row) for row in np.asarray(c2w)]
    (root / "trajectory.log").write_text("\n".join(lines) + "\n")
    if K is not None:
        h, w = frames[0][1].shape
        intr = {"width": w, "height": h, "intrinsic_matrix": np.asarray(K).T.ravel().tolist()}
        (root / "camera_intrinsic.json").write_text(json.dumps(intr))
    return root
