"""ROS 1 bags and ROS 2 bags (sqlite3 or MCAP), read with ``rosbags`` (extra ``.[ros]``).

What is read (docs/data.md, "Recordings"):

* colour: a ``sensor_msgs/Image`` or ``CompressedImage`` topic; depth: an ``Image`` (16UC1 mm,
  32FC1 m) or ``CompressedImage`` (``compressedDepth`` PNG) topic, registered to the colour
  camera. Chosen automatically when the bag holds one of each (a raw topic wins over its own
  ``/compressed`` twin); otherwise ``--set data.rgb_topic=... data.depth_topic=...``.
* intrinsics: the colour topic's sibling ``camera_info`` (``/ns/image_raw`` ->
  ``/ns/camera_info``). TUM RGB-D's own bags (``rgbd_dataset_freiburgN_*.bag``) get the
  calibrated freiburg intrinsics instead (their CameraInfo holds OpenNI defaults).
* timestamps: the header stamps; colour and depth are paired within ``data.max_time_diff_ms``
  (colour frames without a partner are dropped and counted).
* ground truth: a ``geometry_msgs/PoseStamped`` topic (the camera's camera-to-world pose, OpenCV
  axes), when the bag holds exactly one; else, when there is none, the ``/tf`` (+ ``/tf_static``)
  chain from the colour frame up to its root, interpolated at the colour stamps
  (:mod:`sgtool.data.ros_tf`). Never used as the SLAM pose.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from sgtool.data.bag_source import BagSource, MessageRef, Stamped, is_bag
from sgtool.data.recording import RecordedFrame, RecordingSequence
from sgtool.data.ros_image import camera_from_info, decode_colour, decode_depth, image_kind
from sgtool.data.ros_tf import has_tf, read_tf_poses
from sgtool.data.streams import MAX_TIME_DIFF_MS, StreamRefs, associate, clean_depth, nearest
from sgtool.data.tum import PRESETS, preset_from_path, quat_to_matrix
from sgtool.errors import ConfigError, DataError
from sgtool.geometry.camera import Camera

log = logging.getLogger(__name__)

FORMAT = "rosbag"
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
TUM_TOPICS = ("/camera/rgb/image_color", "/camera/depth/image")
_TRANSPORTS = ("/compressed", "/compressedDepth", "/compressed_depth")


def is_rosbag(path: Path) -> bool:
    return is_bag(path)


def base_topic(topic: str) -> str:
    """The raw topic of an image_transport topic (``/a/image/compressed`` -> ``/a/image``)."""
    for t in _TRANSPORTS:
        if topic.endswith(t):
            return topic[: -len(t)]
    return topic


def info_topic(topic: str) -> str:
    """The CameraInfo topic beside an image topic (``/ns/image_raw`` -> ``/ns/camera_info``)."""
    return base_topic(topic).rsplit("/", 1)[0] + "/camera_info"


def image_topics(bag: BagSource) -> dict[str, str | None]:
    """Image topics -> "rgb", "depth" or None (unreadable encoding), from each first message."""
    out = {}
    for topic, typ in sorted(bag.topics.items()):
        if typ in IMAGE_TYPES and bag.counts.get(topic, 0):
            msg = bag.first(topic)
            out[topic] = None if msg is None else image_kind(typ, msg)
    return out


def _describe(bag: BagSource, kinds: dict[str, str | None]) -> str:
    parts = []
    for topic, kind in kinds.items():
        typ = bag.topics[topic].rsplit("/", 1)[-1]
        parts.append(f"{topic} ({typ}, {kind or 'unsupported'}, {bag.counts[topic]} messages)")
    return "; ".join(parts) or "none"


def choose_topic(
    bag: BagSource,
    kinds: dict[str, str | None],
    kind: str,
    wanted: str,
    key: str,
    usable=None,
) -> str:
    """The colour (``kind="rgb"``) or depth topic: ``wanted`` if given, else the only one
    (when several, the only one for which ``usable(topic)`` holds, if given)."""
    hint = "pick them with --set data.rgb_topic=TOPIC data.depth_topic=TOPIC"
    what = "colour" if kind == "rgb" else "depth"
    if wanted:
        if wanted not in bag.topics:
            raise DataError(
                f"{bag.path} has no topic {wanted} (data.{key}); its image topics: "
                f"{_describe(bag, kinds)}"
            )
        if bag.topics[wanted] not in IMAGE_TYPES:
            raise DataError(
                f"{bag.path}: topic {wanted} (data.{key}) holds {bag.topics[wanted]}, not "
                f"images; its image topics: {_describe(bag, kinds)}"
            )
        return wanted
    found = [t for t, k in kinds.items() if k == kind]
    # a raw topic and its own compressed twin are one stream: take the raw one
    found = [t for t in found if t == base_topic(t) or base_topic(t) not in found]
    if len(found) > 1 and usable is not None and sum(map(usable, found)) == 1:
        return next(t for t in found if usable(t))
    if len(found) == 1:
        return found[0]
    if not found:
        raise DataError(
            f"{bag.path} has no {what} image topic sgtool reads; its image topics: "
            f"{_describe(bag, kinds)}; {hint}"
        )
    raise DataError(
        f"{bag.path} has {len(found)} {what} image topics ({', '.join(found)}); {hint} "
        f"(image topics: {_describe(bag, kinds)})"
    )


def read_camera_info(bag: BagSource, image_topic: str) -> Camera:
    topic = info_topic(image_topic)
    if bag.topics.get(topic) != INFO_TYPE or not bag.counts.get(topic):
        raise DataError(
            f"{bag.path}: topic {image_topic} has no CameraInfo (looked for {topic}); record "
            "the camera_info topic too, or convert the bag with known intrinsics"
        )
    return camera_from_info(bag.first(topic), f"{bag.path}:{topic}")


def stamps(items: list[Stamped]) -> tuple[np.ndarray, list[Stamped]]:
    """Sorted stamps [N] s and the items in that order."""
    items = sorted(items, key=lambda s: (s.stamp_s, s.ref.logtime_ns, s.ref.rank))
    return np.array([s.stamp_s for s in items], dtype=np.float64), items


def read_poses(
    bag: BagSource, t_frames: np.ndarray, max_time_diff_ms: float
) -> tuple[list[np.ndarray | None], str | None, list[str]]:
    """Ground-truth c2w per frame from the bag's only PoseStamped topic (nearest in time)."""
    topics = [t for t, typ in bag.topics.items() if typ == POSE_TYPE and bag.counts.get(t)]
    none: list[np.ndarray | None] = [None] * len(t_frames)
    if not topics:
        return none, None, []
    if len(topics) > 1:
        return none, None, [f"{len(topics)} PoseStamped topics ({', '.join(topics)}); none used"]
    t_pose, items = stamps(bag.scan(topics[0], keep=True))
    j, gap = nearest(t_pose, t_frames)
    poses = []
    for jj, g in zip(j, gap, strict=True):
        if g > max_time_diff_ms / 1000.0:
            poses.append(None)
            continue
        p = items[jj].msg.pose
        t = np.array([p.position.x, p.position.y, p.position.z])
        q = np.array([p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w])
        poses.append(quat_to_matrix(t, q))
    missing = sum(p is None for p in poses)
    warn = [f"{missing} frames have no pose on {topics[0]} within {max_time_diff_ms:g} ms"]
    return poses, f"topic {topics[0]}", warn if missing else []


class RosbagSequence(RecordingSequence):
    """Frames decoded from a bag's colour and depth topics.

    Attributes (besides RecordingSequence's): ``bag`` (the open :class:`BagSource`),
    ``units_m`` (metres per 16-bit depth value), ``rgb_topic`` / ``depth_topic``,
    ``dropped_frames`` (colour frames without a depth partner), ``pose_source``.
    """

    format_name = FORMAT
    dropped_frames = 0
    pose_source: str | None = None

    def __init__(self, path, camera, entries, depth_scale, *, bag, units_m=0.001, **options):
        super().__init__(path, camera, entries, depth_scale=depth_scale, **options)
        self.bag = bag
        self.units_m = float(units_m)

    def read_raw(self, entry: RecordedFrame) -> tuple[np.ndarray, np.ndarray]:
        refs: StreamRefs = entry.key
        rgb_ref: MessageRef = refs.rgb
        depth_ref: MessageRef = refs.depth
        rgb_type = self.bag.topics[rgb_ref.topic]
        depth_type = self.bag.topics[depth_ref.topic]
        rgb = decode_colour(rgb_type, self.bag.read(rgb_ref), refs.rgb_name)
        msg = self.bag.read(depth_ref)
        depth = decode_depth(depth_type, msg, refs.depth_name, self.units_m)
        return rgb, clean_depth(depth)


def frame_entries(
    bag: BagSource,
    rgb_topic: str,
    depth_topic: str,
    max_time_diff_ms: float,
) -> tuple[list[RecordedFrame], int, np.ndarray]:
    """Entries of the colour frames with a depth partner, the dropped count, their stamps."""
    t_rgb, rgb_items = stamps(bag.scan(rgb_topic))
    t_depth, depth_items = stamps(bag.scan(depth_topic))
    if not rgb_items or not depth_items:
        empty = rgb_topic if not rgb_items else depth_topic
        raise DataError(f"{bag.path}: topic {empty} holds no messages")
    where = f"{bag.path} ({rgb_topic} / {depth_topic})"
    keep, jd, dropped = associate(t_rgb, t_depth, max_time_diff_ms, where)
    entries = [
        RecordedFrame(
            timestamp=float(t_rgb[k]),
            source_index=int(k),
            key=StreamRefs(
                rgb=rgb_items[k].ref,
                depth=depth_items[j].ref,
                rgb_name=f"{bag.path}:{rgb_topic}#{k}",
                depth_name=f"{bag.path}:{depth_topic}#{j}",
            ),
        )
        for k, j in zip(keep.tolist(), jd.tolist(), strict=True)
    ]
    return entries, dropped, t_rgb[keep]


def depth_scale_of(bag: BagSource, depth_topic: str, units_m: float = 0.001) -> float:
    """Stored depth value per metre of the depth topic (1000 for 16UC1 mm, 1 for 32FC1)."""
    msg = bag.first(depth_topic)
    fmt = getattr(msg, "encoding", None) or getattr(msg, "format", "")
    return 1.0 if fmt.startswith("32FC1") else 1.0 / units_m


def open_rosbag(
    path: Path,
    *,
    rgb_topic: str | None = None,
    depth_topic: str | None = None,
    max_time_diff_ms: float | None = None,
    camera: str | None = None,
    **options,
) -> RosbagSequence:
    """Open a ROS 1 / ROS 2 bag; ``options`` as :func:`sgtool.data.open_sequence`.

    ``camera``: a TUM preset (freiburg1/2/3, ros) whose intrinsics replace the bag's CameraInfo;
    None: TUM's own bags get theirs from the file name, other bags use their CameraInfo."""
    path = Path(path)
    max_time_diff_ms = MAX_TIME_DIFF_MS if max_time_diff_ms is None else float(max_time_diff_ms)
    bag = BagSource(path)
    kinds = image_topics(bag)
    rgb_t = choose_topic(bag, kinds, "rgb", rgb_topic or "", "rgb_topic")
    warnings: list[str] = []
    preset = preset_from_path(path) if all(t in bag.topics for t in TUM_TOPICS) else None
    if camera is not None:
        if camera not in PRESETS:
            raise ConfigError(f"unknown TUM camera {camera!r}; use one of {', '.join(PRESETS)}")
        preset = camera
    camera = PRESETS[preset] if preset is not None else read_camera_info(bag, rgb_t)

    def registered(topic: str) -> bool:
        """The depth topic's own CameraInfo (if any) is the colour camera's."""
        d_info = info_topic(topic)
        if bag.topics.get(d_info) != INFO_TYPE or not bag.counts.get(d_info):
            return True
        dcam = camera_from_info(bag.first(d_info), f"{path}:{d_info}")
        return (dcam.width, dcam.height) == (camera.width, camera.height) and bool(
            np.allclose(dcam.K, camera.K, rtol=1e-3)
        )

    # a driver's raw depth beside its colour-aligned depth: the aligned one is the only usable
    # (TUM's bags: OpenNI default CameraInfo on both, so the check says nothing there)
    usable = registered if preset is None else None
    depth_t = choose_topic(bag, kinds, "depth", depth_topic or "", "depth_topic", usable=usable)
    if preset is None and not registered(depth_t):
        raise DataError(
            f"{path}: depth topic {depth_t} is not registered to colour topic {rgb_t} "
            f"(their CameraInfo differ); record the registered depth (e.g. "
            "aligned_depth_to_color / depth_registered) and pick it with "
            "--set data.depth_topic=TOPIC"
        )
    entries, dropped, t_frames = frame_entries(bag, rgb_t, depth_t, max_time_diff_ms)
    if dropped:
        warnings.append(
            f"{dropped} colour frames have no depth frame within {max_time_diff_ms:g} ms and "
            "are skipped"
        )
    poses, pose_source, pose_warn = read_poses(bag, t_frames, max_time_diff_ms)
    has_pose_topic = any(typ == POSE_TYPE and bag.counts.get(t) for t, typ in bag.topics.items())
    if not has_pose_topic and has_tf(bag.topics):
        frame_id = getattr(getattr(bag.first(rgb_t), "header", None), "frame_id", "")
        poses, pose_source, pose_warn = read_tf_poses(bag, frame_id, t_frames)
    for e, c2w in zip(entries, poses, strict=True):
        e.c2w = c2w
    warnings += pose_warn
    if pose_source is None:
        warnings.append("no PoseStamped topic or /tf tree; the sequence has no ground-truth poses")
    scale = depth_scale_of(bag, depth_t)
    seq = RosbagSequence(path, camera, entries, scale, bag=bag, **options)
    seq.rgb_topic, seq.depth_topic = rgb_t, depth_t
    seq.preset = preset
    seq.dropped_frames = dropped
    seq.pose_source = pose_source
    seq.warnings = warnings + seq.warnings
    return seq
