"""ScanNet scenes exported with the official SensReader (``sens`` -> images).

Layout (docs/formats/scannet.md)::

    SCENE/color/<i>.jpg                  colour (1296x968), resized to the depth resolution
    SCENE/depth/<i>.png                  uint16, metres = value / 1000 (640x480)
    SCENE/pose/<i>.txt                   4x4 camera-to-world; rows of -inf mark invalid poses
    SCENE/intrinsic/intrinsic_depth.txt  4x4 (or 3x3) K of the depth camera
    SCENE/label-filt/<i>.png             optional uint16 label ids, 0 = unannotated -> -1
    SCENE/classes.json                   optional class names (ids = label values)
"""

from __future__ import annotations

from pathlib import Path

from sgtool.data.base import FileSequence, FrameFiles, check_counts
from sgtool.data.io import read_classes, read_depth, read_matrix_file
from sgtool.errors import DataError
from sgtool.geometry.camera import Camera

FORMAT = "scannet"
DEPTH_SCALE = 1000.0
LABEL_IGNORE = (0,)


def is_scannet(path: Path) -> bool:
    path = Path(path)
    return (path / "color").is_dir() and (path / "depth").is_dir() and (path / "intrinsic").is_dir()


def _numbered(folder: Path, exts: tuple[str, ...]) -> dict[int, Path]:
    out = {}
    if not folder.is_dir():
        return out
    for p in folder.iterdir():
        if p.suffix.lower() in exts and p.stem.isdigit():
            out[int(p.stem)] = p
    return out


class ScanNetSequence(FileSequence):
    format_name = FORMAT
    resize_to_depth = True  # colour is 1296x968, depth 640x480 (registered)


def open_scannet(path: Path, **options) -> ScanNetSequence:
    """Open a ScanNet scene folder; ``options`` as :func:`sgtool.data.open_sequence`."""
    path = Path(path)
    colors = _numbered(path / "color", (".jpg", ".jpeg", ".png"))
    depths = _numbered(path / "depth", (".png",))
    check_counts(path, len(colors), len(depths))
    if sorted(colors) != sorted(depths):
        odd = sorted(set(colors) ^ set(depths))[:3]
        raise DataError(
            f"{path} colour and depth frame numbers differ (e.g. {odd}); each color/<i>.jpg "
            "needs depth/<i>.png"
        )
    k_file = path / "intrinsic" / "intrinsic_depth.txt"
    k = read_matrix_file(k_file)
    ids = sorted(colors)
    first = read_depth(depths[ids[0]], DEPTH_SCALE)
    h, w = first.shape
    camera = Camera(width=w, height=h, fx=k[0, 0], fy=k[1, 1], cx=k[0, 2], cy=k[1, 2])
    warnings = []
    poses = _numbered(path / "pose", (".txt",))
    labels = _numbered(path / "label-filt", (".png",))
    entries = []
    n_invalid = 0
    for i in ids:
        c2w = read_matrix_file(poses[i], allow_inf=True) if i in poses else None
        if i in poses and c2w is None:
            n_invalid += 1
        entries.append(
            FrameFiles(
                rgb=colors[i],
                depth=depths[i],
                timestamp=i / 30.0,
                source_index=i,
                c2w=c2w,
                labels=labels.get(i),
            )
        )
    if not poses:
        warnings.append("no pose/ folder; the sequence has no ground-truth poses")
    elif len(poses) < len(ids):
        warnings.append(f"{len(ids) - len(poses)} frames have no pose/<i>.txt")
    if n_invalid:
        warnings.append(f"{n_invalid} frames have invalid (-inf) poses; their c2w is None")
    if labels and len(labels) < len(ids):
        warnings.append(f"label-filt/ has labels for {len(labels)} of {len(ids)} frames")
    # warn when frame numbers skip (missing frames)
    if ids[-1] - ids[0] + 1 != len(ids):
        warnings.append(
            f"frame numbers {ids[0]}..{ids[-1]} have {ids[-1] - ids[0] + 1 - len(ids)} gaps"
        )
    seq = ScanNetSequence(path, camera, entries, DEPTH_SCALE, label_ignore=LABEL_IGNORE, **options)
    if (path / "classes.json").is_file():
        seq.classes, _ = read_classes(path / "classes.json")
    for cand in (path / f"{path.name}_vh_clean_2.ply", path / "mesh.ply"):
        if cand.is_file():
            seq.mesh_path = cand
            break
    seq.warnings = warnings + seq.warnings
    return seq
