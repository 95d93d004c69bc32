"""The generic folder format, for data from any RGB-D sensor.

Layout (docs/formats/folder.md)::

    SEQ/camera.json     {"width": 640, "height": 480, "fx": .., "fy": .., "cx": .., "cy": ..,
                         "depth_scale": 1000, "distortion": [k1, k2, p1, p2, k3] (optional),
                         "fps": 30 (optional), "label_ignore": [255] (optional)}
    SEQ/rgb/*.png|jpg   colour, sorted by name (numbers in names compare as numbers)
    SEQ/depth/*.png     uint16, metres = value / depth_scale; same count and order as rgb/
    SEQ/labels/*.png    optional uint8/uint16 class ids, same count as rgb/
    SEQ/poses.txt       optional: one camera-to-world per frame, 16 (4x4) or 12 (3x4) numbers
    SEQ/classes.json    optional class names and colours (see docs/formats/folder.md)
    SEQ/mesh.ply        optional ground-truth mesh
    SEQ/timestamps.txt  optional: one time in seconds per frame (else frame index / fps)
"""

from __future__ import annotations

import re
from pathlib import Path

from sgtool.data.base import FileSequence, check_counts, numbered_entries
from sgtool.data.io import read_classes, read_json, read_matrix_lines
from sgtool.errors import DataError
from sgtool.geometry.camera import Camera

FORMAT = "folder"
_IMG = (".png", ".jpg", ".jpeg")


def is_folder(path: Path) -> bool:
    path = Path(path)
    return (
        (path / "camera.json").is_file() and (path / "rgb").is_dir() and (path / "depth").is_dir()
    )


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def _images(folder: Path, exts=_IMG) -> list[Path]:
    if not folder.is_dir():
        return []
    return sorted((p for p in folder.iterdir() if p.suffix.lower() in exts), key=_natural_key)


def parse_camera_json(
    path: Path, width: int | None = None, height: int | None = None
) -> tuple[Camera, float | None]:
    """Read ``camera.json`` -> (Camera, depth scale or None); width/height fall back to the
    given image size."""
    d = read_json(path, "camera file")
    d = d.get("camera", d)
    try:
        w = int(d.get("width", d.get("w", width)))
        h = int(d.get("height", d.get("h", height)))
        dist = d.get("distortion")
        cam = Camera(
            width=w,
            height=h,
            fx=float(d["fx"]),
            fy=float(d["fy"]),
            cx=float(d["cx"]),
            cy=float(d["cy"]),
            distortion=tuple(float(x) for x in dist) if dist else None,
        )
        scale = d.get("depth_scale", d.get("scale"))
        scale = float(scale) if scale is not None else None
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(
            f"camera file {path} lacks or mangles {exc}; expected width, height, fx, fy, cx, cy, "
            "depth_scale (docs/formats/folder.md)"
        ) from None
    if scale is not None and not scale > 0:
        raise DataError(f"camera file {path} has depth_scale {scale}; it must be > 0")
    return cam, scale


def _read_timestamps(path: Path) -> list[float]:
    out = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            out.append(float(line.split()[0]))
        except ValueError:
            raise DataError(
                f"{path} line {lineno} is not a time in seconds: {line[:40]!r}"
            ) from None
    return out


class FolderSequence(FileSequence):
    format_name = FORMAT


def open_folder(path: Path, **options) -> FolderSequence:
    """Open a generic folder sequence; ``options`` as :func:`sgtool.data.open_sequence`."""
    path = Path(path)
    cam_file = path / "camera.json"
    if not cam_file.is_file():
        raise DataError(f"{cam_file} does not exist; the folder format needs it (docs/formats/)")
    camera, scale = parse_camera_json(cam_file)
    if scale is None:
        raise DataError(f"camera file {cam_file} lacks depth_scale (stored value per metre)")
    meta = read_json(cam_file, "camera file")
    fps = float(meta.get("fps", 30.0))
    ignore = meta.get("label_ignore", [])
    ignore = tuple(int(x) for x in (ignore if isinstance(ignore, list) else [ignore]))
    rgbs = _images(path / "rgb")
    depths = _images(path / "depth", (".png", ".tif", ".tiff", ".exr"))
    check_counts(path, len(rgbs), len(depths))
    labels = _images(path / "labels", (".png",))
    if labels and len(labels) != len(rgbs):
        raise DataError(
            f"{path / 'labels'} has {len(labels)} images for {len(rgbs)} frames; "
            "give one label image per frame or none"
        )
    warnings = []
    poses: list = []
    pose_file = path / "poses.txt"
    if pose_file.is_file():
        poses = read_matrix_lines(pose_file)
        if len(poses) != len(rgbs):
            raise DataError(
                f"{pose_file} has {len(poses)} poses for {len(rgbs)} frames; give one per frame"
            )
    else:
        warnings.append("no poses.txt; the sequence has no ground-truth poses")
    entries = numbered_entries(
        list(range(len(rgbs))), dict(enumerate(rgbs)), dict(enumerate(depths)), poses,
        dict(enumerate(labels)), fps,
    )  # fmt: skip
    stamp_file = path / "timestamps.txt"
    if stamp_file.is_file():
        stamps = _read_timestamps(stamp_file)
        if len(stamps) != len(entries):
            raise DataError(
                f"{stamp_file} has {len(stamps)} times for {len(entries)} frames; "
                "give one per frame or remove it"
            )
        for e, t in zip(entries, stamps, strict=True):
            e.timestamp = t
    seq = FolderSequence(path, camera, entries, scale, label_ignore=ignore, **options)
    if (path / "classes.json").is_file():
        seq.classes, extra = read_classes(path / "classes.json")
        seq.label_ignore = seq.label_ignore + extra
    if (path / "mesh.ply").is_file():
        seq.mesh_path = path / "mesh.ply"
    seq.warnings = warnings + seq.warnings
    return seq
