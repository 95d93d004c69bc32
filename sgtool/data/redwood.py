"""Redwood / augmented ICL-NUIM folders with a ``trajectory.log``.

Layout (the Redwood and augmented ICL-NUIM downloads, and Open3D's reconstruction system)::

    SEQ/<colour folder>/*.jpg|png   colour: ``color/``, ``image/``, ``rgb/`` or ``*-color/``
    SEQ/<depth folder>/*.png        16-bit millimetres: ``depth/``, ``*-depth-clean/``,
                                    ``*-depth/``
    SEQ/*.log (or *-traj.txt)       trajectory: per frame a line ``id id frame`` and 4 rows of a
                                    camera-to-world matrix (OpenCV axes)
    SEQ/camera_intrinsic.json       optional: Open3D's {"width", "height", "intrinsic_matrix":
                                    9 numbers, column-major}; else camera.json (folder format);
                                    else the PrimeSense defaults these datasets use (525, 525,
                                    319.5, 239.5 at 640x480)

The poses are ground truth; frame ``k`` of the trajectory is the ``k``-th image by name.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sgtool.data.base import FileSequence, FrameFiles, check_counts
from sgtool.data.folder import _images, parse_camera_json
from sgtool.data.io import read_json
from sgtool.errors import DataError
from sgtool.geometry.camera import Camera

FORMAT = "redwood"
PRIMESENSE = Camera(640, 480, 525.0, 525.0, 319.5, 239.5)
_COLOR_DIRS = ("color", "image", "rgb")
_DEPTH_DIRS = ("depth",)


def _find_dir(path: Path, names: tuple[str, ...], suffixes: tuple[str, ...]) -> Path | None:
    for n in names:
        if (path / n).is_dir():
            return path / n
    for p in sorted(path.iterdir()):
        if p.is_dir() and any(p.name.endswith(s) for s in suffixes):
            return p
    return None


def _trajectory_file(path: Path) -> Path | None:
    cands = sorted(path.glob("*.log")) + sorted(path.glob("*-traj.txt"))
    return cands[0] if cands else None


def is_redwood(path: Path) -> bool:
    path = Path(path)
    if not path.is_dir() or _trajectory_file(path) is None:
        return False
    return (
        _find_dir(path, _COLOR_DIRS, ("-color",)) is not None
        and _find_dir(path, _DEPTH_DIRS, ("-depth-clean", "-depth")) is not None
    )


def read_trajectory_log(path: Path) -> list[tuple[int, np.ndarray]]:
    """Read a Redwood ``trajectory.log``: [(frame id, [4, 4] camera-to-world)]."""
    lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    if len(lines) % 5:
        raise DataError(
            f"{path} has {len(lines)} non-empty lines, not a multiple of 5 (a header line "
            "and 4 matrix rows per frame); the trajectory is truncated or not a .log"
        )
    out = []
    for k in range(0, len(lines), 5):
        try:
            head = [int(float(x)) for x in lines[k].split()]
            m = np.array([[float(x) for x in lines[k + r].split()] for r in range(1, 5)])
        except ValueError:
            raise DataError(f"{path} line {k + 1}: expected numbers") from None
        if len(head) != 3 or m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise DataError(f"{path} line {k + 1}: expected 'id id frame' and 4 rows of 4 numbers")
        out.append((head[2], m))
    return out


class RedwoodSequence(FileSequence):
    format_name = FORMAT


def open_redwood(path: Path, **options) -> RedwoodSequence:
    """Open a Redwood / ICL-NUIM folder; ``options`` as :func:`sgtool.data.open_sequence`."""
    path = Path(path)
    traj = _trajectory_file(path)
    cdir = _find_dir(path, _COLOR_DIRS, ("-color",))
    ddir = _find_dir(path, _DEPTH_DIRS, ("-depth-clean", "-depth"))
    if traj is None or cdir is None or ddir is None:
        raise DataError(
            f"{path} lacks a trajectory (*.log), a colour folder or a depth folder "
            "(docs/data.md: Redwood / ICL-NUIM)"
        )
    rgbs, depths = _images(cdir), _images(ddir, (".png",))
    check_counts(path, len(rgbs), len(depths))
    poses = read_trajectory_log(traj)
    bad = [f for f, _ in poses if not 0 <= f < len(rgbs)]
    if bad:
        raise DataError(
            f"{traj} names frame {bad[0]} but {cdir} has {len(rgbs)} images; "
            "the trajectory does not belong to these images"
        )
    by_frame = dict(poses)
    warnings = []
    if len(by_frame) != len(rgbs):
        warnings.append(f"{traj.name} has poses for {len(by_frame)} of {len(rgbs)} frames")
    scale = 1000.0
    if (path / "camera_intrinsic.json").is_file():
        d = read_json(path / "camera_intrinsic.json", "camera intrinsics")
        try:
            K = np.array(d["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T  # column-major
            camera = Camera(int(d["width"]), int(d["height"]), K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"{path / 'camera_intrinsic.json'} is malformed ({exc})") from None
    elif (path / "camera.json").is_file():
        camera, s = parse_camera_json(path / "camera.json")
        scale = s or scale
    else:
        camera = PRIMESENSE
        warnings.append("no camera_intrinsic.json: assuming the PrimeSense intrinsics 525/525")
    entries = [
        FrameFiles(rgb=r, depth=d, timestamp=k / 30.0, source_index=k, c2w=by_frame.get(k))
        for k, (r, d) in enumerate(zip(rgbs, depths, strict=True))
    ]
    seq = RedwoodSequence(path, camera, entries, scale, **options)
    seq.warnings = warnings + seq.warnings
    return seq
