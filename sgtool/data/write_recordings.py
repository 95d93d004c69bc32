"""Small recordings written with each format's own writer, from frames in memory.

For the tests and ``scripts/bench_recordings.py``: a ROS 1 bag, ROS 2 bags (sqlite3, MCAP)
and a RealSense-layout bag with ``rosbags``' writers, a Record3D ``.r3d`` with ``zipfile`` and
LZFSE, a Stray Scanner folder with OpenCV's video writer. Frames are uint8 colour [H, W, 3]
RGB and uint16 depth [H, W] in millimetres (the units every one of these formats stores).
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from sgtool.geometry.camera import Camera


@dataclass
class RawFrames:
    """Frames to write: colour [N][H, W, 3] uint8 RGB, depth [N][H, W] uint16 mm, poses."""

    camera: Camera
    rgb: list[np.ndarray]
    depth_mm: list[np.ndarray]
    timestamps: list[float]
    c2w: list[np.ndarray] = field(default_factory=list)  # [4, 4] OpenCV axes, or empty


def frames_from_sequence(seq, n: int | None = None) -> RawFrames:
    """The first ``n`` frames of a :class:`~sgtool.data.types.Sequence`, quantised."""
    rgb, depth, ts, poses = [], [], [], []
    for i in range(len(seq) if n is None else min(n, len(seq))):
        f = seq[i]
        rgb.append(np.round(f.rgb * 255).clip(0, 255).astype(np.uint8))
        depth.append(np.round(f.depth_m * 1000).clip(0, 65535).astype(np.uint16))
        ts.append(float(f.timestamp))
        if f.c2w is not None:
            poses.append(np.asarray(f.c2w, dtype=np.float64))
    return RawFrames(seq.camera, rgb, depth, ts, poses if len(poses) == len(rgb) else [])


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """(qx, qy, qz, qw) of the rotation of a [4, 4] or [3, 3] matrix."""
    r = np.asarray(m, dtype=np.float64)[:3, :3]
    w = np.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = np.sqrt(max(0.0, 1.0 + r[0, 0] - r[1, 1] - r[2, 2])) / 2
    y = np.sqrt(max(0.0, 1.0 - r[0, 0] + r[1, 1] - r[2, 2])) / 2
    z = np.sqrt(max(0.0, 1.0 - r[0, 0] - r[1, 1] + r[2, 2])) / 2
    x = np.copysign(x, r[2, 1] - r[1, 2])
    y = np.copysign(y, r[0, 2] - r[2, 0])
    z = np.copysign(z, r[1, 0] - r[0, 1])
    q = np.array([x, y, z, w])
    return q / np.linalg.norm(q)


# ROS ---------------------------------------------------------------------------------------
class RosMessages:
    """Message builders for one typestore (ROS 1 Noetic or ROS 2 Humble)."""

    def __init__(self, ros1: bool):
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = ros1
        self.ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        self.T = self.ts.types

    def serialize(self, msg) -> bytes:
        if self.ros1:
            return self.ts.serialize_ros1(msg, msg.__msgtype__)
        return self.ts.serialize_cdr(msg, msg.__msgtype__)

    def header(self, t: float, frame: str = "camera"):
        sec = int(np.floor(t))
        stamp = self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)))
        if self.ros1:
            return self.T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
        return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def image(self, t: float, img: np.ndarray, encoding: str, frame: str = "camera"):
        img = np.ascontiguousarray(img)
        h, w = img.shape[:2]
        data = img.view(np.uint8).reshape(-1)
        return self.T["sensor_msgs/msg/Image"](
            header=self.header(t, frame), height=h, width=w, encoding=encoding, is_bigendian=0,
            step=data.size // h, data=data,
        )  # fmt: skip

    def compressed(self, t: float, data: bytes, fmt: str, frame: str = "camera"):
        return self.T["sensor_msgs/msg/CompressedImage"](
            header=self.header(t, frame), format=fmt, data=np.frombuffer(data, np.uint8).copy()
        )

    def camera_info(self, t: float, cam: Camera):
        K = cam.K.reshape(-1)
        d = np.array(cam.distortion or (0.0,) * 5, dtype=np.float64)
        R = np.eye(3).reshape(-1)
        P = np.array([cam.fx, 0, cam.cx, 0, 0, cam.fy, cam.cy, 0, 0, 0, 1, 0], dtype=np.float64)
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        names = ("D", "K", "R", "P") if self.ros1 else ("d", "k", "r", "p")
        return self.T["sensor_msgs/msg/CameraInfo"](
            header=self.header(t), height=cam.height, width=cam.width,
            distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi,
            **dict(zip(names, (d, K, R, P), strict=True)),
        )  # fmt: skip

    def pose(self, t: float, c2w: np.ndarray):
        q = matrix_to_quat(c2w)
        g = "geometry_msgs/msg/"
        pose = self.T[g + "Pose"](
            position=self.T[g + "Point"](x=c2w[0, 3], y=c2w[1, 3], z=c2w[2, 3]),
            orientation=self.T[g + "Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        )
        return self.T[g + "PoseStamped"](header=self.header(t, "world"), pose=pose)

    def transform(self, m: np.ndarray):
        q = matrix_to_quat(m)
        g = "geometry_msgs/msg/"
        return self.T[g + "Transform"](
            translation=self.T[g + "Vector3"](x=m[0, 3], y=m[1, 3], z=m[2, 3]),
            rotation=self.T[g + "Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        )

    def tf_message(self, transforms: list[tuple[float, str, str, np.ndarray]]):
        """A ``tf2_msgs/TFMessage`` of (stamp s, parent frame, child frame, [4, 4] parent <-
        child) transforms."""
        if "tf2_msgs/msg/TFMessage" not in self.T:  # ROS 1 Noetic's store lacks it
            from rosbags.typesys import get_types_from_msg

            text = "geometry_msgs/TransformStamped[] transforms"
            self.ts.register(get_types_from_msg(text, "tf2_msgs/msg/TFMessage"))
            self.T = self.ts.types
        g = "geometry_msgs/msg/TransformStamped"
        return self.T["tf2_msgs/msg/TFMessage"](
            transforms=[
                self.T[g](header=self.header(t, parent), child_frame_id=child,
                          transform=self.transform(m))
                for t, parent, child, m in transforms
            ]
        )  # fmt: skip

    def float32(self, v: float):
        return self.T["std_msgs/msg/Float32"](data=float(v))


def compressed_depth(depth_mm: np.ndarray) -> bytes:
    """compressedDepth payload of 16UC1 depth: the 12-byte header, then the PNG."""
    import struct

    ok, png = cv2.imencode(".png", depth_mm.astype(np.uint16))
    assert ok
    return struct.pack("<iff", 0, 0.0, 0.0) + png.tobytes()


def compressed_depth_32f(depth_m: np.ndarray, quantization: float = 100.0, max_depth=10.0):
    """compressedDepth payload of 32FC1 depth: quantised inverse depth, as the ROS plugin
    writes it (q = A / d + B with A = Q (Q + 1), B = 1 - Q / max_depth)."""
    import struct

    a = quantization * (quantization + 1.0)
    b = 1.0 - quantization / max_depth
    q = np.zeros(depth_m.shape, np.uint16)
    ok = depth_m > 0
    q[ok] = np.clip(a / depth_m[ok] + b, 1, 65535).astype(np.uint16)
    ok_enc, png = cv2.imencode(".png", q)
    assert ok_enc
    return struct.pack("<iff", 0, a, b) + png.tobytes()


def write_rosbag(
    path: Path,
    frames: RawFrames,
    *,
    storage: str = "ros1",
    rgb_topic: str = "/camera/color/image_raw",
    depth_topic: str = "/camera/aligned_depth_to_color/image_raw",
    depth_encoding: str = "16UC1",
    compressed: bool = False,
    camera_info: bool = True,
    poses_topic: str | None = "/camera/pose",
    depth_offset_s: float = 0.0,
    depth_format: str | None = None,
    skip_depth: tuple[int, ...] = (),
    extra_rgb_topics: tuple[str, ...] = (),
    unregistered_depth_topic: str | None = None,
    rgb_frame: str = "camera",
    tf: tuple[tuple[float, str, str, np.ndarray], ...] = (),
    tf_static: tuple[tuple[str, str, np.ndarray], ...] = (),
) -> Path:
    """A bag (``storage`` "ros1", "sqlite3" or "mcap") with colour, depth, camera info and
    (when ``frames.c2w``) PoseStamped topics. ``depth_encoding``: 16UC1 (mm) or 32FC1 (m);
    ``compressed``: colour as PNG CompressedImage, depth as compressedDepth (``depth_format``
    overrides its format string); ``depth_offset_s`` shifts the depth stamps; frames in
    ``skip_depth`` have no depth message; ``extra_rgb_topics`` get a copy of the colour (as a
    CompressedImage when the name ends in ``/compressed``); ``unregistered_depth_topic`` gets
    a copy of the depth with a sibling camera_info of another camera (a driver's raw depth).
    ``rgb_frame``: the colour images' ``header.frame_id``; ``tf``: (stamp s, parent, child,
    [4, 4] parent <- child) transforms, one ``/tf`` message each; ``tf_static``: (parent,
    child, transform), one ``/tf_static`` message at the start."""
    ros = RosMessages(storage == "ros1")
    path = Path(path)
    if storage == "ros1":
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
    img_t = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    rgb_name = rgb_topic + ("/compressed" if compressed else "")
    depth_name = depth_topic + ("/compressedDepth" if compressed else "")
    with writer as w:
        conn = {
            "rgb": w.add_connection(rgb_name, img_t, typestore=ros.ts),
            "depth": w.add_connection(depth_name, img_t, typestore=ros.ts),
        }
        if camera_info:
            info = rgb_topic.rsplit("/", 1)[0] + "/camera_info"
            conn["info"] = w.add_connection(info, "sensor_msgs/msg/CameraInfo", typestore=ros.ts)
        for topic in extra_rgb_topics:
            typ = "sensor_msgs/msg/" + (
                "CompressedImage" if topic.endswith("/compressed") else "Image"
            )
            conn[topic] = w.add_connection(topic, typ, typestore=ros.ts)
        if unregistered_depth_topic:
            conn["raw_depth"] = w.add_connection(unregistered_depth_topic, img_t, typestore=ros.ts)
            info = unregistered_depth_topic.rsplit("/", 1)[0] + "/camera_info"
            conn["raw_info"] = w.add_connection(
                info, "sensor_msgs/msg/CameraInfo", typestore=ros.ts
            )
        if frames.c2w and poses_topic:
            conn["pose"] = w.add_connection(
                poses_topic, "geometry_msgs/msg/PoseStamped", typestore=ros.ts
            )
        if tf or tf_static:
            tf_type = ros.tf_message([]).__msgtype__
        if tf_static:
            c = w.add_connection("/tf_static", tf_type, typestore=ros.ts)
            t0 = min(frames.timestamps)
            msg = ros.tf_message([(t0, p, ch, m) for p, ch, m in tf_static])
            w.write(c, int(round(t0 * 1e9)) + 999_000_000, ros.serialize(msg))
        if tf:
            c = w.add_connection("/tf", tf_type, typestore=ros.ts)
            for t, p, ch, m in sorted(tf, key=lambda x: x[0]):
                msg = ros.tf_message([(t, p, ch, m)])
                w.write(c, int(round(t * 1e9)) + 1_000_000_100, ros.serialize(msg))
        for i, t in enumerate(frames.timestamps):
            t_ns = int(round(t * 1e9)) + 1_000_000_000  # receive times: a second after start
            rgb, depth = frames.rgb[i], frames.depth_mm[i]
            if compressed:
                ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                assert ok
                rgb_msg = ros.compressed(t, png.tobytes(), "rgb8; png compressed bgr8", rgb_frame)
                if depth_encoding == "32FC1":
                    payload = compressed_depth_32f(depth.astype(np.float32) / 1000.0)
                else:
                    payload = compressed_depth(depth)
                fmt = depth_format or f"{depth_encoding}; compressedDepth png"
                depth_msg = ros.compressed(t + depth_offset_s, payload, fmt)
            else:
                rgb_msg = ros.image(t, rgb, "rgb8", rgb_frame)
                d = depth if depth_encoding != "32FC1" else depth.astype(np.float32) / 1000.0
                depth_msg = ros.image(t + depth_offset_s, d, depth_encoding)
            w.write(conn["rgb"], t_ns, ros.serialize(rgb_msg))
            if i not in skip_depth:
                w.write(conn["depth"], t_ns + 1000, ros.serialize(depth_msg))
            if "raw_depth" in conn:
                c = frames.camera
                other = Camera(c.width, c.height, c.fx + 5, c.fy + 5, c.cx, c.cy)
                w.write(conn["raw_depth"], t_ns + 1500, ros.serialize(depth_msg))
                w.write(conn["raw_info"], t_ns + 1600, ros.serialize(ros.camera_info(t, other)))
            for topic in extra_rgb_topics:
                if topic.endswith("/compressed"):
                    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                    msg = ros.compressed(t, jpg.tobytes(), "rgb8; jpeg compressed bgr8")
                else:
                    msg = ros.image(t, rgb, "rgb8")
                w.write(conn[topic], t_ns + 500, ros.serialize(msg))
            if "info" in conn:
                w.write(conn["info"], t_ns + 2000, ros.serialize(ros.camera_info(t, frames.camera)))
            if "pose" in conn:
                w.write(conn["pose"], t_ns + 3000, ros.serialize(ros.pose(t, frames.c2w[i])))
    return path


def write_realsense_bag(
    path: Path,
    frames: RawFrames,
    *,
    depth_units_m: float = 0.001,
    depth_camera: Camera | None = None,
    depth_frames: list[np.ndarray] | None = None,
    color_to_depth: np.ndarray | None = None,
) -> Path:
    """A bag in librealsense's recorder layout: Depth_0 on sensor_0 (mono16, in units of
    ``depth_units_m``), Color_0 on sensor_1 (rgb8), their ``info/camera_info``, the
    ``option/Depth_Units/value`` and each stream's extrinsics ``tf/0`` to the depth stream
    (``color_to_depth``: colour-camera -> depth-camera transform; identity = aligned)."""
    from rosbags.rosbag1 import Writer

    ros = RosMessages(True)
    dcam = depth_camera or frames.camera
    depth_frames = depth_frames if depth_frames is not None else frames.depth_mm
    c2d = np.eye(4) if color_to_depth is None else np.asarray(color_to_depth)
    d0, c1 = "/device_0/sensor_0/Depth_0", "/device_0/sensor_1/Color_0"
    img_t = "sensor_msgs/msg/Image"
    with Writer(Path(path)) as w:
        cd = w.add_connection(f"{d0}/image/data", img_t, typestore=ros.ts)
        cc = w.add_connection(f"{c1}/image/data", img_t, typestore=ros.ts)
        info = "sensor_msgs/msg/CameraInfo"
        cdi = w.add_connection(f"{d0}/info/camera_info", info, typestore=ros.ts)
        cci = w.add_connection(f"{c1}/info/camera_info", info, typestore=ros.ts)
        units = w.add_connection(
            "/device_0/sensor_0/option/Depth_Units/value", "std_msgs/msg/Float32",
            typestore=ros.ts,
        )  # fmt: skip
        tf_t = "geometry_msgs/msg/Transform"
        dtf = w.add_connection(f"{d0}/tf/0", tf_t, typestore=ros.ts)
        ctf = w.add_connection(f"{c1}/tf/0", tf_t, typestore=ros.ts)
        w.write(cdi, 1, ros.serialize(ros.camera_info(0.0, dcam)))
        w.write(cci, 1, ros.serialize(ros.camera_info(0.0, frames.camera)))
        w.write(units, 1, ros.serialize(ros.float32(depth_units_m)))
        w.write(dtf, 1, ros.serialize(ros.transform(np.eye(4))))
        w.write(ctf, 1, ros.serialize(ros.transform(c2d)))
        for i, t in enumerate(frames.timestamps):
            t_ns = int(round(t * 1e9)) + 1_000_000_000
            raw = np.round(depth_frames[i].astype(np.float64) * 0.001 / depth_units_m)
            w.write(cd, t_ns, ros.serialize(ros.image(t, raw.astype(np.uint16), "mono16")))
            w.write(cc, t_ns + 1000, ros.serialize(ros.image(t, frames.rgb[i], "rgb8")))
    return Path(path)


# phones ------------------------------------------------------------------------------------
def write_record3d(path: Path, frames: RawFrames, *, colour_scale: int = 2) -> Path:
    """A Record3D ``.r3d``: ``metadata`` JSON (colour intrinsics K column-major, sizes, fps,
    ARKit poses [qx, qy, qz, qw, tx, ty, tz] with OpenGL camera axes), ``rgbd/N.jpg`` at
    ``colour_scale`` x the depth size, LZFSE ``rgbd/N.depth`` float32 metres, ``rgbd/N.conf``."""
    import lzfse

    cam = frames.camera
    s = colour_scale
    w, h = cam.width * s, cam.height * s
    ccam = cam.resized(w, h)
    K = np.array([[ccam.fx, 0, ccam.cx], [0, ccam.fy, ccam.cy], [0, 0, 1]], dtype=np.float64)
    gl = np.diag([1.0, -1.0, -1.0, 1.0])
    poses = []
    for c2w in frames.c2w:
        m = c2w @ gl  # OpenCV camera axes -> ARKit's OpenGL axes
        poses.append([*matrix_to_quat(m).tolist(), *m[:3, 3].tolist()])
    meta = {
        "w": w, "h": h, "dw": cam.width, "dh": cam.height, "fps": 30,
        "K": K.T.reshape(-1).tolist(), "cameraType": 1, "poses": poses,
        "frameTimestamps": list(frames.timestamps),
    }  # fmt: skip
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr("metadata", json.dumps(meta))
        for i in range(len(frames.rgb)):
            big = cv2.resize(frames.rgb[i], (w, h), interpolation=cv2.INTER_NEAREST)
            ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(big, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, 100])  # fmt: skip
            assert ok
            z.writestr(f"rgbd/{i}.jpg", jpg.tobytes())
            d = frames.depth_mm[i].astype(np.float32) / 1000.0
            z.writestr(f"rgbd/{i}.depth", lzfse.compress(d.tobytes()))
            conf = np.full(d.shape, 2, np.uint8)
            z.writestr(f"rgbd/{i}.conf", lzfse.compress(conf.tobytes()))
    return Path(path)


def write_stray(path: Path, frames: RawFrames, *, colour_scale: int = 2) -> Path:
    """A Stray Scanner folder: ``rgb.mp4`` (``colour_scale`` x the depth size, OpenCV's mp4v),
    ``depth/%06d.png`` uint16 mm, ``confidence/%06d.png``, ``camera_matrix.csv`` (colour
    intrinsics), ``odometry.csv`` (timestamp, frame, x, y, z, qx, qy, qz, qw: ARKit, OpenGL
    camera axes)."""
    path = Path(path)
    (path / "depth").mkdir(parents=True, exist_ok=True)
    (path / "confidence").mkdir(exist_ok=True)
    cam = frames.camera
    s = colour_scale
    w, h = cam.width * s, cam.height * s
    ccam = cam.resized(w, h)
    video = cv2.VideoWriter(str(path / "rgb.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30, (w, h))
    video.set(cv2.VIDEOWRITER_PROP_QUALITY, 100)
    for i in range(len(frames.rgb)):
        big = cv2.resize(frames.rgb[i], (w, h), interpolation=cv2.INTER_NEAREST)
        video.write(cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(path / "depth" / f"{i:06d}.png"), frames.depth_mm[i])
        cv2.imwrite(str(path / "confidence" / f"{i:06d}.png"), np.full(cam_shape(cam), 2, np.uint8))
    video.release()
    np.savetxt(path / "camera_matrix.csv", ccam.K, delimiter=",", fmt="%.10f")
    rows = io.StringIO()
    rows.write("timestamp, frame, x, y, z, qx, qy, qz, qw\n")
    gl = np.diag([1.0, -1.0, -1.0, 1.0])
    for i, c2w in enumerate(frames.c2w):
        m = c2w @ gl
        q = matrix_to_quat(m)
        vals = [frames.timestamps[i], i, *m[:3, 3].tolist(), *q.tolist()]
        rows.write(", ".join(f"{v:.12g}" if isinstance(v, float) else str(v) for v in vals) + "\n")
    (path / "odometry.csv").write_text(rows.getvalue())
    return path


def cam_shape(cam: Camera) -> tuple[int, int]:
    return cam.height, cam.width
