"""Object instances from a semantic Gaussian map.

Every Gaussian with opacity >= ``min_opacity`` takes the classifier's argmax class; classes
named in ``structure`` (walls, floor, ceiling) are kept out. Each remaining class's Gaussians
are split in 3D (:mod:`sgtool.objects.clustering`) by their positions (the centres, or the
centres moved onto the rendered surface, :mod:`sgtool.objects.surface`); a part with at
least ``min_gaussians`` Gaussians is an instance with

    centroid      mean of its positions after a ``centroid_voxel`` voxel down-sampling (so the
                  surface counts by area, not by how densely the SLAM run sampled it)
    aabb / obb    boxes around each position grown by its ``pad`` (what one point stands
                  for: half a pixel footprint on the surface, or the Gaussian's radius), each
                  side at the ``trim`` quantile (1 %) so stray border points do not set it
    confidence    mean softmax probability of its class over its Gaussians
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from sgtool.errors import ConfigError
from sgtool.objects.boxes import aabb_of, obb_of
from sgtool.objects.clustering import METHODS, split
from sgtool.objects.schema import ObjectInstance

#: class names kept as structure, not objects (case-insensitive)
STRUCTURE_CLASSES = ("wall", "floor", "ceiling")


@dataclass
class ExtractOptions:
    """How Gaussians become instances (``sgtool objects`` options)."""

    min_gaussians: int = 30  # smallest instance, in Gaussians
    eps: float = 0.08  # clustering distance, metres (DBSCAN radius / voxel size)
    method: str = "dbscan"  # "dbscan" (Open3D) or "voxel" (connected components)
    min_opacity: float = 0.1  # Gaussians below this opacity are ignored
    trim: float = 0.01  # box sides at this quantile of the points, not the extreme point
    surface: bool = True  # move the centres onto the rendered surface first
    max_views: int = 40  # frames rendered for that (spread over the run)
    centroid_voxel: float = 0.02  # metres; voxel size of the centroid's down-sampling
    structure: tuple[str, ...] = STRUCTURE_CLASSES

    def check(self) -> None:
        if self.min_gaussians < 1:
            raise ConfigError(f"--min-gaussians must be >= 1; got {self.min_gaussians}")
        if not self.eps > 0:
            raise ConfigError(f"--eps must be > 0 metres; got {self.eps}")
        if self.method not in METHODS:
            raise ConfigError(f"unknown --method {self.method!r}; use one of {', '.join(METHODS)}")
        if not 0 <= self.min_opacity < 1:
            raise ConfigError(f"--min-opacity must be in [0, 1); got {self.min_opacity}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["structure"] = list(self.structure)
        return d


def voxel_mean(points: np.ndarray, voxel: float) -> np.ndarray:
    """[3] mean of the per-voxel means of ``points`` [N, 3] (area-uniform surface centroid)."""
    if voxel <= 0:
        return points.mean(0)
    keys = np.floor(points / voxel).astype(np.int64)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inv, points)
    return (sums / counts[:, None]).mean(0)


def structure_ids(class_names: list[str], structure: tuple[str, ...]) -> set[int]:
    """Class ids whose name is a structure class."""
    low = {s.lower() for s in structure}
    return {i for i, n in enumerate(class_names) if n.lower() in low}


def extract_instances(
    points: np.ndarray,  # [N, 3] metres, one position per Gaussian
    pad: np.ndarray,  # [N] metres each position's box growth
    opacity: np.ndarray,  # [N] in [0, 1]
    probs: np.ndarray,  # [N, C] classifier softmax
    class_names: list[str],
    options: ExtractOptions | None = None,
) -> list[ObjectInstance]:
    """Instances of every non-structure class, ids 0.. by class id then decreasing size.

    ``members`` of each instance index the input Gaussians.
    """
    options = options or ExtractOptions()
    options.check()
    means = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pad_all = np.asarray(pad, dtype=np.float64).reshape(-1)
    labels = probs.argmax(1) if len(probs) else np.zeros(0, dtype=np.int64)
    keep = np.asarray(opacity) >= options.min_opacity
    skip = structure_ids(class_names, options.structure)
    out: list[ObjectInstance] = []
    for c in range(probs.shape[1]):
        if c in skip:
            continue
        idx = np.nonzero(keep & (labels == c))[0]
        if len(idx) < options.min_gaussians:
            continue
        parts = split(means[idx], options.method, options.eps, options.min_gaussians)
        for k in range(int(parts.max()) + 1 if len(parts) else 0):
            members = idx[parts == k]
            pts = means[members]
            pad = pad_all[members]
            name = class_names[c] if c < len(class_names) else f"class_{c}"
            out.append(
                ObjectInstance(
                    id=len(out),
                    class_id=c,
                    class_name=name,
                    centroid=voxel_mean(pts, options.centroid_voxel),
                    aabb=aabb_of(pts, pad, options.trim),
                    obb=obb_of(pts, pad, options.trim),
                    num_gaussians=len(members),
                    confidence=float(probs[members, c].mean()),
                    members=members,
                )
            )
    return out
