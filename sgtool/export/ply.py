"""Gaussian PLY: the standard 3DGS layout plus semantic embeddings and labels.

One binary little-endian ``vertex`` element, no list properties, in this order:

    x y z                 centre, metres (float)
    nx ny nz              0 (3DGS writes them; nothing reads them)
    f_dc_0 f_dc_1 f_dc_2  degree-0 SH colour, f_dc = (rgb - 0.5) / SH_C0
    opacity               logit of the opacity (viewers apply a sigmoid)
    scale_0 scale_1 scale_2  log radius, repeated (isotropic; viewers apply exp)
    rot_0 rot_1 rot_2 rot_3  1 0 0 0 (identity quaternion, w first)
    sem_0 .. sem_{F-1}    semantic embedding (float)
    label                 class id of the classifier's argmax (int), -1 without a classifier
    rgb_0 rgb_1 rgb_2     the exact stored colour (float): f_dc alone loses the last bit in
                          float32, so sgtool reads these when present (lossless round trip)

Class names go in a ``comment sgtool classes [...]`` header line and in a classes.json beside.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sgtool.errors import DataError
from sgtool.export.common import (
    CLASSES_JSON,
    class_names_from_comments,
    classes_comment,
    write_classes_json,
    write_ply_atomic,
)
from sgtool.map.gaussian_map import GaussianMap

#: zeroth spherical-harmonic basis constant, 1 / (2 sqrt(pi))
SH_C0 = 0.28209479177387814

BASE_PROPERTIES = (
    ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
    + ["scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
)  # fmt: skip


@dataclass
class GaussianPly:
    """What :func:`read_gaussian_ply` returns."""

    map: GaussianMap
    labels: np.ndarray  # [N] int64, -1 = none
    class_names: list[str] | None


def gaussian_ply_dtype(num_features: int) -> np.dtype:
    """The structured vertex dtype written by :func:`write_gaussian_ply`."""
    fields = [(n, "<f4") for n in BASE_PROPERTIES]
    fields += [(f"sem_{i}", "<f4") for i in range(num_features)]
    fields += [("label", "<i4")]
    fields += [(f"rgb_{i}", "<f4") for i in range(3)]
    return np.dtype(fields)


def write_gaussian_ply(
    path: str | Path,
    gmap: GaussianMap,
    labels: np.ndarray | None = None,  # [N] int, -1 = unlabelled
    class_names: list[str] | None = None,
    class_colors: list[tuple[int, int, int]] | None = None,
    *,
    write_legend: bool = True,
) -> Path:
    """Write ``gmap`` as a 3DGS-layout PLY at ``path`` (atomic) and classes.json beside it.

    Args:
        path: the .ply file to write.
        gmap: the map (any device; copied to CPU float32).
        labels: [N] class ids per Gaussian, or None (written as -1).
        class_names, class_colors: the legend (comment + classes.json).
        write_legend: also write ``classes.json`` next to the PLY.

    Returns:
        the path written.
    """
    path = Path(path)
    sd = gmap.state_dict()
    n, f = len(gmap), gmap.num_features
    means = sd["means"].float().numpy()
    rgb = sd["rgb"].float().numpy()
    log_r = sd["log_radii"].float().numpy()
    if labels is None:
        labels = np.full(n, -1, dtype=np.int64)
    labels = np.asarray(labels).reshape(-1)
    if labels.shape[0] != n:
        raise ValueError(f"labels has {labels.shape[0]} entries for {n} Gaussians")
    v = np.zeros(n, dtype=gaussian_ply_dtype(f))
    for i, k in enumerate("xyz"):
        v[k] = means[:, i]
    f_dc = (rgb.astype(np.float64) - 0.5) / SH_C0
    for i in range(3):
        v[f"f_dc_{i}"] = f_dc[:, i]
        v[f"scale_{i}"] = log_r
        v[f"rgb_{i}"] = rgb[:, i]
    v["opacity"] = sd["opacity_logits"].float().numpy()
    v["rot_0"] = 1.0
    emb = sd["embeddings"].float().numpy()
    for i in range(f):
        v[f"sem_{i}"] = emb[:, i]
    v["label"] = labels.astype(np.int32)

    from plyfile import PlyElement

    write_ply_atomic(path, [PlyElement.describe(v, "vertex")], classes_comment(class_names))
    if write_legend:
        num = len(class_names) if class_names else int(labels.max()) + 1 if n else 0
        write_classes_json(path.parent / CLASSES_JSON, class_names, class_colors, num)
    return path


def read_gaussian_ply(path: str | Path) -> GaussianPly:
    """Read a Gaussian PLY (sgtool's, or any 3DGS file with isotropic-compatible fields).

    Colour comes from ``rgb_*`` when present, else ``0.5 + SH_C0 * f_dc_*``; the radius is
    ``exp(mean(scale_*))``; embeddings are ``sem_*`` (none: F = 0); labels ``label`` (else -1).

    Raises:
        DataError: the file is missing, not a PLY, or lacks the 3DGS vertex properties.
    """
    from plyfile import PlyData, PlyParseError

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file; give a Gaussian PLY written by `sgtool export`")
    try:
        ply = PlyData.read(str(path))
        vert = ply["vertex"].data
    except (PlyParseError, KeyError, ValueError, OSError) as exc:
        raise DataError(
            f"{path}: not a Gaussian PLY ({exc}); export one with `sgtool export`"
        ) from exc
    names = set(vert.dtype.names or ())
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0"]
    missing = [k for k in need if k not in names]
    if missing:
        raise DataError(f"{path}: vertex lacks {missing}; not a 3DGS Gaussian PLY")

    def col(k: str) -> np.ndarray:
        return np.asarray(vert[k], dtype=np.float32)

    means = np.stack([col("x"), col("y"), col("z")], 1)
    if all(f"rgb_{i}" in names for i in range(3)):
        rgb = np.stack([col(f"rgb_{i}") for i in range(3)], 1)
    else:
        f_dc = np.stack([vert[f"f_dc_{i}"].astype(np.float64) for i in range(3)], 1)
        rgb = (0.5 + SH_C0 * f_dc).astype(np.float32)
    scales = [col(f"scale_{i}") for i in range(3) if f"scale_{i}" in names]
    log_r = scales[0] if len(scales) == 1 else np.mean(np.stack(scales, 1), 1, dtype=np.float64)
    nsem = 0
    while f"sem_{nsem}" in names:
        nsem += 1
    emb = (
        np.stack([col(f"sem_{i}") for i in range(nsem)], 1)
        if nsem
        else np.zeros((len(vert), 0), np.float32)
    )
    labels = (
        np.asarray(vert["label"], dtype=np.int64)
        if "label" in names
        else np.full(len(vert), -1, np.int64)
    )
    gmap = GaussianMap(
        {
            "means": torch.from_numpy(np.ascontiguousarray(means)),
            "log_radii": torch.from_numpy(np.ascontiguousarray(log_r, dtype=np.float32)),
            "rgb": torch.from_numpy(np.ascontiguousarray(rgb)),
            "opacity_logits": torch.from_numpy(np.ascontiguousarray(col("opacity"))),
            "embeddings": torch.from_numpy(np.ascontiguousarray(emb)),
        }
    )
    return GaussianPly(gmap, labels, class_names_from_comments(ply.comments))
