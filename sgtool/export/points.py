"""MeshLab-friendly point cloud of the Gaussian centres.

Binary little-endian PLY, one ``vertex`` element:

    x y z               float, metres
    red green blue      uchar: the Gaussian colour (``--color rgb``) or its class colour
                        (``--color semantic``)
    quality             float: the label again, so MeshLab shows it as the per-vertex scalar
                        (Render > Color > Per Vertex Quality, or the Quality histogram)
    label               int: class id, -1 = unlabelled

A classes.json legend (names, colours) is written beside it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sgtool.errors import ConfigError
from sgtool.export.common import CLASSES_JSON, classes_comment, label_colors, write_classes_json
from sgtool.export.common import write_ply_atomic as _write

COLOR_MODES = ("rgb", "semantic")

POINTS_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    + [("quality", "<f4"), ("label", "<i4")]
)


def rgb_to_uint8(rgb: np.ndarray) -> np.ndarray:
    """[N, 3] float colours (nominally [0, 1]) -> uint8, clipped and rounded."""
    return np.clip(np.rint(np.asarray(rgb, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)


def write_points_ply(
    path: str | Path,
    points: np.ndarray,  # [N, 3] metres
    rgb: np.ndarray,  # [N, 3] float in [0, 1]
    labels: np.ndarray | None = None,  # [N] int, -1 = unlabelled
    class_names: list[str] | None = None,
    class_colors: list[tuple[int, int, int]] | None = None,
    *,
    color: str = "rgb",
) -> Path:
    """Write a coloured, labelled point cloud PLY (atomic) and classes.json beside it.

    Args:
        color: "rgb" colours points by ``rgb``; "semantic" by the class colour of ``labels``.

    Raises:
        ConfigError: unknown ``color``, or "semantic" without labels.
    """
    if color not in COLOR_MODES:
        raise ConfigError(f"unknown --color {color!r}; use one of {', '.join(COLOR_MODES)}")
    path = Path(path)
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    n = len(points)
    if labels is None:
        if color == "semantic":
            raise ConfigError("--color semantic needs labels, but this run has no classifier")
        labels = np.full(n, -1, dtype=np.int64)
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    num_classes = len(class_names) if class_names else (int(labels.max()) + 1 if n else 0)
    cols = (
        label_colors(labels, num_classes, class_colors)
        if color == "semantic"
        else rgb_to_uint8(np.asarray(rgb).reshape(-1, 3))
    )
    v = np.zeros(n, dtype=POINTS_DTYPE)
    v["x"], v["y"], v["z"] = points[:, 0], points[:, 1], points[:, 2]
    v["red"], v["green"], v["blue"] = cols[:, 0], cols[:, 1], cols[:, 2]
    v["quality"] = labels.astype(np.float32)
    v["label"] = labels.astype(np.int32)

    from plyfile import PlyElement

    _write(path, [PlyElement.describe(v, "vertex")], classes_comment(class_names))
    write_classes_json(path.parent / CLASSES_JSON, class_names, class_colors, num_classes)
    return path
