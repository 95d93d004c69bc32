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
}


#: formats whose recording is one file, not a folder
FILE_FORMATS: set[str] = {"mkv", "sens", "nerfstudio"}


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
    register_depth: bool = True,
) -> Sequence:
    """Open an RGB-D sequence of any known format.

    Args:
        path: the dataset folder, or the recording file (``FILE_FORMATS``).
        format: one of ``FORMATS``; None auto-detects (:func:`sgtool.data.detect.detect_format`).
        start, stop, stride: frame range, ``frames[start:stop:stride]`` of the raw sequence.
        downscale: image resize factor (0.5 halves each side; intrinsics scaled to match).
        crop: pixels removed from every border (after resizing).
        camera: TUM intrinsics preset ("freiburg1", "freiburg2", "freiburg3", "ros"); None picks
            it from the folder name. Only the TUM format uses it.
        register_depth: for recordings whose depth is in its own camera's frame (``.mkv``):
            reproject it into the colour camera (True) or keep the depth camera's frame and
            resample colour (False) (:mod:`sgtool.data.registration`); other formats ignore it.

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
    if format == "tum":
        options["camera"] = camera
    elif camera is not None:
        raise ConfigError(f"--camera applies to the TUM format only, not {format!r}")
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
]
