"""nerfstudio ``transforms.json`` folders with depth (``depth_file_path`` per frame).

Layout::

    SEQ/transforms.json   {"fl_x", "fl_y", "cx", "cy", "w", "h", optional "k1", "k2", "k3",
                           "p1", "p2", optional "depth_unit_scale_factor" (metres per stored
                           unit, default 0.001 = millimetres), "frames": [{"file_path",
                           "depth_file_path", "transform_matrix"}, ...]}
    SEQ/<file_path>       colour; SEQ/<depth_file_path> 16-bit depth (paths relative to SEQ)

``transform_matrix`` is the camera-to-world in OpenGL / Blender axes (x right, y up, z
backwards); sgtool's poses use OpenCV axes (y down, z forward): ``c2w_cv = c2w_gl @ diag(1, -1,
-1, 1)``. The poses are ground truth, never the SLAM pose. Frames keep the file's order.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sgtool.data.base import FileSequence, FrameFiles
from sgtool.data.io import read_depth, read_json
from sgtool.errors import DataError
from sgtool.geometry.camera import Camera

FORMAT = "nerfstudio"
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def _json_path(path: Path) -> Path:
    path = Path(path)
    return path if path.is_file() else path / "transforms.json"


def is_nerfstudio(path: Path) -> bool:
    p = _json_path(path)
    if p.name != "transforms.json" or not p.is_file():
        return False
    try:
        return "depth_file_path" in p.read_text(errors="replace")[:200_000]
    except OSError:
        return False


class NerfstudioSequence(FileSequence):
    format_name = FORMAT


def open_nerfstudio(path: Path, **options) -> NerfstudioSequence:
    """Open a nerfstudio folder (or its transforms.json); ``options`` as
    :func:`sgtool.data.open_sequence`."""
    jp = _json_path(path)
    root = jp.parent
    d = read_json(jp, "nerfstudio transforms file")
    frames = d.get("frames")
    if not isinstance(frames, list) or not frames:
        raise DataError(f"{jp} has no frames; expected a nerfstudio transforms.json")

    def intr(src: dict, key: str, where: str) -> float:
        v = src.get(key, d.get(key))
        if v is None:
            raise DataError(
                f"{jp} lacks {key!r} ({where}); nerfstudio needs fl_x, fl_y, cx, cy, w, h"
            )
        return float(v)

    try:
        dist = [float(d.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2", "k3")]
        camera = Camera(
            width=int(intr({}, "w", "top level")),
            height=int(intr({}, "h", "top level")),
            fx=intr({}, "fl_x", "top level"),
            fy=intr({}, "fl_y", "top level"),
            cx=intr({}, "cx", "top level"),
            cy=intr({}, "cy", "top level"),
            distortion=tuple(dist) if any(dist) else None,
        )
    except (TypeError, ValueError) as exc:
        raise DataError(f"{jp}: malformed intrinsics ({exc})") from None
    scale_m = float(d.get("depth_unit_scale_factor", 1e-3))
    if not scale_m > 0:
        raise DataError(f"{jp}: depth_unit_scale_factor {scale_m} must be > 0")
    entries = []
    for k, fr in enumerate(frames):
        if "depth_file_path" not in fr:
            raise DataError(
                f"{jp}: frame {k} ({fr.get('file_path')}) has no depth_file_path; sgtool needs "
                "depth for every frame"
            )
        for key in ("fl_x", "fl_y", "cx", "cy", "w", "h"):
            if key in fr and float(fr[key]) != float(d.get(key, fr[key])):
                raise DataError(
                    f"{jp}: frame {k} has its own {key}; per-frame intrinsics are not supported"
                )
        try:
            m = np.array(fr["transform_matrix"], dtype=np.float64)
            if m.shape == (3, 4):
                m = np.vstack([m, [0, 0, 0, 1]])
            if m.shape != (4, 4) or not np.all(np.isfinite(m)):
                raise ValueError("not a finite 4x4 matrix")
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"{jp}: frame {k} transform_matrix is malformed ({exc})") from None
        entries.append(
            FrameFiles(
                rgb=root / fr["file_path"],
                depth=root / fr["depth_file_path"],
                timestamp=float(fr.get("timestamp", k / 30.0)),
                source_index=k,
                c2w=m @ GL_TO_CV,
            )
        )
    # depth of another size than the colour (phone LiDAR exports): frames at the depth's size
    first = read_depth(entries[0].depth, 1.0)
    resize = first.shape != (camera.height, camera.width)
    if resize:
        camera = camera.resized(first.shape[1], first.shape[0])
    seq = NerfstudioSequence(root, camera, entries, 1.0 / scale_m, **options)
    seq.resize_to_depth = resize
    return seq
