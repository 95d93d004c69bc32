"""Dataset layer: one module per input format, all yielding the same Frame / Sequence.

Use :func:`open_sequence`; ``FORMATS`` names the formats it knows (docs/formats/).
"""

from __future__ import annotations

from pathlib import Path

from sgtool.data.types import IGNORE_LABEL, ClassInfo, Frame, Sequence
from sgtool.geometry.camera import Camera

#: format name -> one-line description (docs/formats/<name>.md describes each).
FORMATS: dict[str, str] = {
    "replica": "Replica, NICE-SLAM/SplaTAM layout (results/frame*.jpg, depth*.png, traj.txt); "
    "also what `sgtool synth` writes",
    "replica_semnerf": "Replica, Semantic-NeRF layout "
    "(rgb/, depth/, semantic_class/, traj_w_c.txt)",
    "tum": "TUM RGB-D (rgb.txt, depth.txt, groundtruth.txt)",
    "scannet": "ScanNet exported frames (color/, depth/, pose/, intrinsic/, label-filt/)",
    "folder": "generic folder (rgb/, depth/, optional labels/ and poses.txt, camera.json)",
    "mkv": "Azure Kinect / Orbbec Femto recording (.mkv: COLOR, DEPTH, calibration.json)",
    "sens": "ScanNet raw stream (.sens: colour, depth, both intrinsics, per-frame poses)",
    "nerfstudio": "nerfstudio folder (transforms.json with depth_file_path, OpenGL poses)",
    "redwood": "Redwood / augmented ICL-NUIM folder (colour/, depth/, trajectory.log)",
    "rosbag": "ROS 1 .bag or ROS 2 bag (sqlite3 / MCAP): Image / CompressedImage + CameraInfo "
    "topics (extra .[ros])",
    "realsense": "Intel RealSense .bag (librealsense's recorder layout; extra .[ros])",
    "record3d": "Record3D .r3d (iPhone / iPad LiDAR; extra .[phone])",
    "stray": "Stray Scanner folder (rgb.mp4, depth/, odometry.csv, camera_matrix.csv)",
}

#: reader options of the recording formats (``data.*`` keys); other formats ignore them
READER_OPTIONS = ("rgb_topic", "depth_topic", "max_time_diff_ms", "register_depth")
_READER_FORMATS = {
    "rosbag": ("rgb_topic", "depth_topic", "max_time_diff_ms"),
    "realsense": ("max_time_diff_ms",),
    "tum": ("max_time_diff_ms",),
}


def reader_options(data_config) -> dict:
    """The reader options (:data:`READER_OPTIONS`) of a ``data`` config section (any object
    with those attributes; missing ones are left out)."""
    return {k: getattr(data_config, k) for k in READER_OPTIONS if hasattr(data_config, k)}


#: formats whose recording is one file, not a folder (a ROS 2 bag may be either)
FILE_FORMATS: set[str] = {"mkv", "sens", "nerfstudio", "rosbag", "realsense", "record3d"}


def open_sequence(
    path: str | Path,
    format: str | None = None,  # noqa: A002 - the CLI option's name
    *,
    start: int = 0,
    stop: int | None = None,
    stride: int = 1,
    downscale: float = 1.0,
    crop: int = 0,
    camera: str | None = None,
    rgb_topic: str | None = None,
    depth_topic: str | None = None,
    max_time_diff_ms: float | None = None,
    register_depth: bool = True,
) -> Sequence:
    """Open an RGB-D sequence of any known format.

    Args:
        path: the dataset folder, or the recording file or folder (``FILE_FORMATS``; a ROS 2
            bag is a folder).
        format: one of ``FORMATS``; None auto-detects (:func:`sgtool.data.detect.detect_format`).
        start, stop, stride: frame range, ``frames[start:stop:stride]`` of the raw sequence.
        downscale: image resize factor (0.5 halves each side; intrinsics scaled to match).
        crop: pixels removed from every border (after resizing).
        camera: TUM intrinsics preset ("freiburg1", "freiburg2", "freiburg3", "ros"); None picks
            it from the folder name. The TUM format uses it, and a ROS bag takes its
            intrinsics from the preset instead of its CameraInfo when it is given.
        rgb_topic, depth_topic: the colour / depth topics of a ROS bag (None or "": the only
            one); other formats ignore them.
        max_time_diff_ms: the largest colour-depth time gap of a frame (ROS and RealSense
            bags, TUM; default 20 ms); other formats ignore it.
        register_depth: for recordings whose depth is in its own camera's frame (``.mkv``,
            unaligned RealSense): reproject it into the colour camera (True) or keep the depth
            camera's frame and resample colour (False) (:mod:`sgtool.data.registration`); other
            formats ignore it.

    Returns:
        a :class:`Sequence` whose frames have rgb [H, W, 3] float32, depth_m [H, W] float32
        metres, c2w [4, 4] or None, labels [H, W] int64 or None.

    Raises:
        DataError: the path is missing, of no known format, or has bad files.
        ConfigError: an option is out of range.
    """
    import inspect

    from sgtool.data.detect import detect_format, opener
    from sgtool.errors import ConfigError, DataError

    path = Path(path)
    if not path.exists():
        raise DataError(f"{path} does not exist; give the path of a dataset folder or recording")
    if format is None:
        format = detect_format(path)
    elif format not in FORMATS:
        raise ConfigError(f"unknown format {format!r}; use one of {', '.join(FORMATS)}")
    if not path.is_dir() and format not in FILE_FORMATS:
        raise DataError(f"{path} is not a folder; the {format} format is a dataset folder")
    options = dict(start=start, stop=stop, stride=stride, downscale=downscale, crop=crop)
    if format == "tum" or (format == "rosbag" and camera is not None):
        options["camera"] = camera
    elif camera is not None:
        raise ConfigError(
            f"--camera applies to the TUM format (and TUM's ROS bags) only, not {format!r}"
        )
    given = dict(rgb_topic=rgb_topic, depth_topic=depth_topic, max_time_diff_ms=max_time_diff_ms)
    for key in _READER_FORMATS.get(format, ()):
        if given[key] not in (None, ""):
            options[key] = given[key]
    if format == "tum" and "max_time_diff_ms" in options:
        options["max_gap"] = float(options.pop("max_time_diff_ms")) / 1000.0
    open_fn = opener(format)
    if "register_depth" in inspect.signature(open_fn).parameters:
        options["register_depth"] = register_depth
    return open_fn(path, **options)


__all__ = [
    "FORMATS",
    "IGNORE_LABEL",
    "Camera",
    "ClassInfo",
    "Frame",
    "Sequence",
    "open_sequence",
    "reader_options",
]
