"""Replica as rendered for Semantic-NeRF (Zhi et al. 2021).

Layout (docs/formats/replica_semnerf.md)::

    SEQ/rgb/rgb_<i>.png                      colour
    SEQ/depth/depth_<i>.png                  uint16, metres = value / 1000
    SEQ/semantic_class/semantic_class_<i>.png  optional uint8 class ids, 0 = void -> -1
    SEQ/traj_w_c.txt                         one row-major 4x4 camera-to-world per line
    SEQ/camera.json                          optional intrinsics (as the folder format);
                                             else a 90 degree horizontal field of view
    SEQ/classes.json                         optional class names (ids = label values)
"""

from __future__ import annotations

import re
from pathlib import Path

from sgtool.data.base import FileSequence, check_counts, numbered_entries
from sgtool.data.io import read_classes, read_depth, read_matrix_lines
from sgtool.errors import DataError
from sgtool.geometry.camera import Camera

FORMAT = "replica_semnerf"
DEPTH_SCALE = 1000.0
LABEL_IGNORE = (0,)


def is_replica_semnerf(path: Path) -> bool:
    path = Path(path)
    return (
        (path / "rgb").is_dir()
        and (path / "depth").is_dir()
        and ((path / "traj_w_c.txt").is_file() or (path / "semantic_class").is_dir())
    )


def _numbered(folder: Path, prefix: str) -> dict[int, Path]:
    rx = re.compile(rf"{prefix}_(\d+)\.png$", re.IGNORECASE)
    out = {}
    if folder.is_dir():
        for p in folder.iterdir():
            m = rx.match(p.name)
            if m:
                out[int(m.group(1))] = p
    return out


def camera_from_json(path: Path, width: int, height: int) -> tuple[Camera, float | None]:
    """Read a folder-format ``camera.json`` -> (Camera, depth scale or None)."""
    from sgtool.data.folder import parse_camera_json

    return parse_camera_json(path, width, height)


class ReplicaSemNerfSequence(FileSequence):
    format_name = FORMAT


def open_replica_semnerf(path: Path, **options) -> ReplicaSemNerfSequence:
    """Open a Semantic-NeRF Replica sequence; ``options`` as :func:`sgtool.data.open_sequence`."""
    path = Path(path)
    rgbs = _numbered(path / "rgb", "rgb")
    depths = _numbered(path / "depth", "depth")
    labels = _numbered(path / "semantic_class", "semantic_class")
    check_counts(path, len(rgbs), len(depths))
    if sorted(rgbs) != sorted(depths):
        odd = sorted(set(rgbs) ^ set(depths))[:3]
        raise DataError(
            f"{path} colour and depth frame numbers differ (e.g. {odd}); each rgb/rgb_<i>.png "
            "needs depth/depth_<i>.png"
        )
    ids = sorted(rgbs)
    warnings = []
    scale = DEPTH_SCALE
    h, w = read_depth(depths[ids[0]], DEPTH_SCALE).shape
    if (path / "camera.json").is_file():
        camera, s = camera_from_json(path / "camera.json", w, h)
        scale = s or scale
    else:
        camera = Camera(width=w, height=h, fx=w / 2, fy=w / 2, cx=(w - 1) / 2, cy=(h - 1) / 2)
        warnings.append("no camera.json; assuming the Semantic-NeRF 90 degree field of view")
    traj = path / "traj_w_c.txt"
    poses = read_matrix_lines(traj) if traj.is_file() else []
    if not traj.is_file():
        warnings.append("no traj_w_c.txt; the sequence has no ground-truth poses")
    elif len(poses) < ids[-1] + 1:
        warnings.append(f"{traj} has {len(poses)} poses for frames up to {ids[-1]}")
    entries = numbered_entries(ids, rgbs, depths, poses, labels)
    seq = ReplicaSemNerfSequence(path, camera, entries, scale, label_ignore=LABEL_IGNORE, **options)
    if (path / "classes.json").is_file():
        seq.classes, _ = read_classes(path / "classes.json")
    seq.warnings = warnings + seq.warnings
    return seq
