"""Decoding ``sensor_msgs`` images and camera info (deserialised by rosbags) to numpy.

Colour: ``Image`` rgb8 / bgr8 / rgba8 / bgra8 / mono8 (and 8UC1 / 8UC3 as mono / bgr), or a
``CompressedImage`` (JPEG / PNG). Depth: ``Image`` 16UC1 / mono16 (``units_m`` metres per
value, 1 mm in ROS) or 32FC1 (metres), or a ``CompressedImage`` of the ``compressedDepth``
transport: a 12-byte header (int32 format, float32 depthQuantA, float32 depthQuantB), then a
16-bit PNG holding the raw 16UC1 values or, for 32FC1 depth, the quantised inverse depth
``q = A / d + B`` (0 = invalid), which is dequantised as ``d = A / (q - B)``.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

from sgtool.errors import DataError
from sgtool.geometry.camera import Camera

COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8UC1", "8UC3")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
_PNG_MAGIC = b"\x89PNG"


def _pixels(msg, where: str) -> np.ndarray:
    """[h, w, c] array of a raw ``Image`` (row padding and byte order handled)."""
    enc = msg.encoding
    dtype, ch = {
        "rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "8UC3": (np.uint8, 3),
        "rgba8": (np.uint8, 4), "bgra8": (np.uint8, 4),
        "mono8": (np.uint8, 1), "8UC1": (np.uint8, 1),
        "16UC1": (np.uint16, 1), "mono16": (np.uint16, 1), "32FC1": (np.float32, 1),
    }[enc]  # fmt: skip
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * ch * dt.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < row or data.size < h * step:
        raise DataError(
            f"{where}: image message holds {data.size} bytes, {h}x{w} {enc} needs "
            f"{h * max(step, row)}; the recording is truncated or corrupt"
        )
    rows = data[: h * step].reshape(h, step)[:, :row]
    return np.ascontiguousarray(rows).view(dt).reshape(h, w, ch).astype(dtype)


def image_kind(msgtype: str, msg) -> str | None:
    """ "rgb", "depth" or None (an image of an encoding sgtool does not read) for one message."""
    if msgtype.endswith("CompressedImage"):
        return "depth" if "compresseddepth" in msg.format.lower() else "rgb"
    if msg.encoding in DEPTH_ENCODINGS:
        return "depth"
    if msg.encoding in COLOUR_ENCODINGS:
        return "rgb"
    return None


def decode_colour(msgtype: str, msg, where: str) -> np.ndarray:
    """-> [h, w, 3] float32 RGB in [0, 1]."""
    if msgtype.endswith("CompressedImage"):
        bgr = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DataError(f"{where}: cannot decode the {msg.format!r} compressed image")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    if msg.encoding not in COLOUR_ENCODINGS:
        raise DataError(
            f"{where}: colour encoding {msg.encoding!r} is not supported; record "
            f"{', '.join(COLOUR_ENCODINGS[:5])} or a compressed image"
        )
    px = _pixels(msg, where)
    code = {
        "bgr8": cv2.COLOR_BGR2RGB, "8UC3": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB,
        "bgra8": cv2.COLOR_BGRA2RGB, "mono8": cv2.COLOR_GRAY2RGB, "8UC1": cv2.COLOR_GRAY2RGB,
    }.get(msg.encoding)  # fmt: skip
    rgb = px if code is None else cv2.cvtColor(px, code)
    return rgb.reshape(px.shape[0], px.shape[1], 3).astype(np.float32) / 255.0


def decode_depth(msgtype: str, msg, where: str, units_m: float = 0.001) -> np.ndarray:
    """-> [H, W] float32 metres, 0 = invalid. ``units_m``: metres per 16-bit value."""
    if msgtype.endswith("CompressedImage"):
        return _decode_compressed_depth(msg, where, units_m)
    if msg.encoding not in DEPTH_ENCODINGS:
        raise DataError(
            f"{where}: depth encoding {msg.encoding!r} is not supported; use 16UC1 (mm), mono16 "
            "or 32FC1 (metres)"
        )
    px = _pixels(msg, where)[..., 0]
    depth = px.astype(np.float32) if px.dtype == np.float32 else to_metres(px, units_m)
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def to_metres(values: np.ndarray, units_m: float) -> np.ndarray:
    """Stored 16-bit depth -> float32 metres, as :func:`sgtool.data.io.read_depth` computes it
    (a division by the values per metre, so a bag and a folder of the same depth agree
    bit for bit)."""
    return values.astype(np.float32) / np.float32(1.0 / units_m)


def _decode_compressed_depth(msg, where: str, units_m: float) -> np.ndarray:
    fmt = msg.format
    low = fmt.lower()
    data = bytes(np.asarray(msg.data, dtype=np.uint8))
    if "compresseddepth" not in low:
        # a plain compressed image on a depth topic: a 16-bit PNG of raw values
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None or img.dtype != np.uint16 or img.ndim != 2:
            raise DataError(
                f"{where}: compressed depth format {fmt!r} is not supported; record the "
                "compressedDepth transport (PNG) or raw 16UC1 / 32FC1 images"
            )
        return to_metres(img, units_m)
    if "rvl" in low:
        raise DataError(
            f"{where}: compressedDepth encoding {fmt!r} (RVL) is not supported; record it with "
            "the PNG format (compressed_depth_image_transport format=png) or raw images"
        )
    depth_type = fmt.split(";")[0].strip()
    if depth_type not in ("16UC1", "32FC1"):
        raise DataError(
            f"{where}: compressedDepth of {depth_type!r} images is not supported; "
            "16UC1 and 32FC1 are"
        )
    quant_a = quant_b = 0.0
    png = data
    if data[12:16] == _PNG_MAGIC:
        _, quant_a, quant_b = struct.unpack("<iff", data[:12])
        png = data[12:]
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise DataError(f"{where}: cannot decode the compressedDepth PNG ({fmt!r})")
    if depth_type == "16UC1":
        return to_metres(img, units_m)
    if quant_a == 0.0:
        raise DataError(f"{where}: 32FC1 compressedDepth without its quantisation header")
    q = img.astype(np.float32)
    with np.errstate(divide="ignore"):
        depth = np.float32(quant_a) / (q - np.float32(quant_b))
    return np.where(img > 0, depth, 0.0).astype(np.float32)


def camera_from_info(msg, where: str) -> Camera:
    """Intrinsics and distortion of a ``sensor_msgs/CameraInfo`` (ROS 1 ``K``/``D`` or ROS 2
    ``k``/``d`` field names)."""
    k = np.asarray(getattr(msg, "k", getattr(msg, "K", None)), dtype=np.float64).reshape(-1)
    d = np.asarray(getattr(msg, "d", getattr(msg, "D", ())), dtype=np.float64).reshape(-1)
    if k.size != 9 or not np.all(np.isfinite(k)) or k[0] <= 0 or k[4] <= 0:
        raise DataError(
            f"{where}: CameraInfo holds no calibration (K = {k.tolist()}); calibrate the camera "
            "or record its camera_info"
        )
    model = getattr(msg, "distortion_model", "") or ""
    dist = tuple(float(x) for x in d[:8]) if d.size and np.any(d != 0) else None
    # librealsense names OpenCV's model "Brown Conrady"; zero coefficients need no model
    if dist and model not in ("plumb_bob", "rational_polynomial", "Brown Conrady", ""):
        raise DataError(
            f"{where}: distortion model {model!r} is not supported; plumb_bob (Brown Conrady) "
            "and rational_polynomial are"
        )
    fx, fy, cx, cy = (float(k[i]) for i in (0, 4, 2, 5))
    return Camera(int(msg.width), int(msg.height), fx, fy, cx, cy, dist)
