"""Intel RealSense ``.bag`` recordings (librealsense's recorder layout), read with ``rosbags``
(extra ``.[ros]``; no librealsense needed).

Layout (a ROS 1 bag)::

    /device_0/sensor_N/Depth_0/image/data         sensor_msgs/Image, mono16 / 16UC1
    /device_0/sensor_N/Depth_0/info/camera_info   the depth camera's intrinsics
    /device_0/sensor_N/option/Depth_Units/value   std_msgs/Float32, metres per depth value
    /device_0/sensor_M/Color_0/image/data         sensor_msgs/Image, rgb8 / bgr8 / ...
    /device_0/sensor_M/Color_0/info/camera_info   the colour camera's intrinsics
    /device_0/sensor_K/<Stream>_0/tf/0            geometry_msgs/Transform: that stream's frame
                                                  -> the reference stream's frame (extrinsics)

Frames are colour images with a depth image within ``data.max_time_diff_ms`` (header stamps).
Depth already aligned to colour (same intrinsics, identity extrinsics) is used as it is;
otherwise it is reprojected into the colour camera (:mod:`sgtool.data.registration`).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from sgtool.data.bag_source import ROS1_MAGIC, BagSource, magic
from sgtool.data.recording import Rig
from sgtool.data.ros_image import camera_from_info
from sgtool.data.rosbag import RosbagSequence, frame_entries
from sgtool.data.streams import MAX_TIME_DIFF_MS
from sgtool.data.tum import quat_to_matrix
from sgtool.errors import DataError
from sgtool.geometry.camera import Camera

FORMAT = "realsense"
_STREAM_RE = re.compile(r"^(/device_0/sensor_\d+)/(Depth|Color)_0/image/data$")
DEFAULT_UNITS_M = 0.001


def _streams(topics) -> dict[str, str]:
    """ "Depth" / "Color" -> image topic."""
    out: dict[str, str] = {}
    for t in topics:
        m = _STREAM_RE.match(t)
        if m:
            out.setdefault(m.group(2), t)
    return out


def is_realsense(path: Path) -> bool:
    path = Path(path)
    if not (path.is_file() and magic(path).startswith(ROS1_MAGIC)):
        return False
    try:
        bag = BagSource(path)
    except DataError:
        return False
    try:
        return "Depth" in _streams(bag.topics)
    finally:
        bag.close()


def stream_root(image_topic: str) -> str:
    """``/device_0/sensor_0/Depth_0/image/data`` -> ``/device_0/sensor_0/Depth_0``."""
    return image_topic.rsplit("/image/data", 1)[0]


def _extrinsic(bag: BagSource, root: str) -> np.ndarray:
    """The stream -> reference transform [4, 4] of ``root`` (identity when not recorded)."""
    topic = f"{root}/tf/0"
    if topic not in bag.topics:
        return np.eye(4)
    tf = bag.first(topic)
    t = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
    q = np.array([tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w])
    return quat_to_matrix(t, q)


def _camera(bag: BagSource, root: str) -> Camera:
    topic = f"{root}/info/camera_info"
    msg = bag.first(topic) if topic in bag.topics else None
    if msg is None:
        raise DataError(
            f"{bag.path}: stream {root} has no CameraInfo ({topic}); the recording is "
            "incomplete: re-record it with the RealSense Viewer or rs-record"
        )
    return camera_from_info(msg, f"{bag.path}:{topic}")


def depth_units(bag: BagSource, depth_root: str) -> float:
    """Metres per stored depth value (``option/Depth_Units``; 1 mm when not recorded)."""
    sensor = depth_root.rsplit("/", 1)[0]
    names = [f"{sensor}/option/{n}/value" for n in ("Depth_Units", "Depth Units")]
    topic = next((t for t in names if t in bag.topics), names[0])
    msg = bag.first(topic) if topic in bag.topics else None
    # a float32 on the wire: 7 significant digits (0.001, not 0.0010000000475)
    units = float(f"{float(msg.data):.7g}") if msg is not None else DEFAULT_UNITS_M
    if not units > 0:
        raise DataError(f"{bag.path}: {topic} is {units}; depth units must be > 0 metres")
    return units


def is_aligned(dcam: Camera, ccam: Camera, depth_to_color: np.ndarray) -> bool:
    same_size = (dcam.width, dcam.height) == (ccam.width, ccam.height)
    return (
        same_size
        and np.allclose(dcam.K, ccam.K, rtol=1e-4, atol=1e-6)
        and (dcam.distortion or None) == (ccam.distortion or None)
        and np.allclose(depth_to_color, np.eye(4), atol=1e-6)
    )


class RealSenseSequence(RosbagSequence):
    """A RealSense bag: a :class:`RosbagSequence` whose ``rig`` (None when the depth is
    aligned to colour) registers the depth (``register_depth``) or resamples the colour."""

    format_name = FORMAT

    @property
    def registered(self) -> bool:
        """The depth is reprojected into the colour camera."""
        return self.rig is not None and self.register_depth


def open_realsense(
    path: Path,
    *,
    max_time_diff_ms: float | None = None,
    register_depth: bool = True,
    **options,
) -> RealSenseSequence:
    """Open a RealSense ``.bag``; ``options`` as :func:`sgtool.data.open_sequence`."""
    path = Path(path)
    max_time_diff_ms = MAX_TIME_DIFF_MS if max_time_diff_ms is None else float(max_time_diff_ms)
    bag = BagSource(path)
    streams = _streams(bag.topics)
    for name in ("Depth", "Color"):
        if name not in streams:
            raise DataError(
                f"{path} has no {name} stream (/device_0/sensor_N/{name}_0/image/data); "
                "record depth and colour together"
            )
    d_root, c_root = stream_root(streams["Depth"]), stream_root(streams["Color"])
    dcam, ccam = _camera(bag, d_root), _camera(bag, c_root)
    units = depth_units(bag, d_root)
    # each tf/0 maps its stream into the reference stream: depth -> ref -> colour
    depth_to_color = np.linalg.inv(_extrinsic(bag, c_root)) @ _extrinsic(bag, d_root)
    warnings: list[str] = []
    rig = None
    if not is_aligned(dcam, ccam, depth_to_color):
        rig = Rig(depth_camera=dcam, color_camera=ccam, depth_to_color=depth_to_color)
        warnings.append(
            "depth reprojected into the colour camera (unaligned streams)"
            if register_depth
            else "frames in the depth camera, colour resampled (data.register_depth=false)"
        )
    entries, dropped, _ = frame_entries(bag, streams["Color"], streams["Depth"], max_time_diff_ms)
    if dropped:
        warnings.append(
            f"{dropped} colour frames have no depth frame within {max_time_diff_ms:g} ms and "
            "are skipped"
        )
    warnings.append("a RealSense recording holds no ground-truth poses")
    seq = RealSenseSequence(
        path, ccam, entries, float(f"{1.0 / units:.7g}"), bag=bag, units_m=units, rig=rig,
        register_depth=register_depth, **options,
    )  # fmt: skip
    seq.rgb_topic, seq.depth_topic = streams["Color"], streams["Depth"]
    seq.dropped_frames = dropped
    seq.warnings = warnings + seq.warnings
    return seq
