"""Object instances from a semantic Gaussian map.

Every Gaussian with opacity >= ``min_opacity`` takes the classifier's argmax class; classes
named in ``structure`` (walls, floor, ceiling) are kept out. Each remaining class's Gaussians
are split in 3D (:mod:`sgtool.objects.clustering`) by their positions (the centres, or the
centres moved onto the rendered surface, :mod:`sgtool.objects.surface`) into parts of at least
``min_part`` Gaussians; parts whose boxes are closer than ``eps`` are one instance (the ground
truth's definition, :mod:`sgtool.synth.objects`: it joins a lamp's thin pole to its shade);
with the run's renders, flat coplanar instances whose gap no view observed are one (a rug seen
only at its two ends, :mod:`sgtool.objects.gaps`); an instance with at least
``min_gaussians`` Gaussians has

    aabb / obb    boxes around each position grown by its ``pad`` (what one point stands
                  for: half a pixel footprint on the surface, or the Gaussian's radius) within
                  its tangent plane (``tangent_pad``), extended onto a wall / floor right
                  behind a side (``support``, :mod:`sgtool.objects.support`), each side at the
                  ``trim`` quantile (1 %) so stray border points do not set it
    centroid      the centre of the aabb (a surface mean depends on which faces a run saw)
    confidence    mean softmax probability of its class over its Gaussians
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from sgtool.errors import ConfigError
from sgtool.objects.boxes import aabb_of, obb_of, point_normals
from sgtool.objects.clustering import METHODS, split
from sgtool.objects.gaps import GapOptions, join_unseen_gaps
from sgtool.objects.schema import ObjectInstance
from sgtool.objects.support import SupportOptions, support_points
from sgtool.objects.views import ViewStack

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
    min_part: int = 5  # smallest clustered part kept for merging, in Gaussians
    tangent_pad: bool = True  # grow points only within their tangent plane (PCA normals)
    support: bool = True  # extend box sides onto a wall / floor right behind them
    support_gap: float = 0.05  # metres; furthest such a plane may lie beyond the side
    join_gaps: bool = True  # join flat coplanar instances across a gap no view observed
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

    def support_options(self) -> SupportOptions:
        return SupportOptions(max_gap=self.support_gap)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["structure"] = list(self.structure)
        return d


def structure_ids(class_names: list[str], structure: tuple[str, ...]) -> set[int]:
    """Class ids whose name is a structure class."""
    low = {s.lower() for s in structure}
    return {i for i, n in enumerate(class_names) if n.lower() in low}


def _merge_touching(boxes: list[tuple[np.ndarray, np.ndarray]], gap: float) -> np.ndarray:
    """[K] group of each part: connected components of "boxes closer than ``gap``" (m)."""
    if not boxes:
        return np.zeros(0, dtype=np.int64)
    lo = np.array([b[0] for b in boxes])
    hi = np.array([b[1] for b in boxes])
    touch = np.all((lo[:, None] <= hi[None] + gap) & (lo[None] <= hi[:, None] + gap), axis=-1)
    group = np.arange(len(boxes))
    while True:
        new = np.where(touch, group[None, :], len(boxes)).min(1)
        if np.array_equal(new, group):
            return group
        group = new


def extract_instances(
    points: np.ndarray,  # [N, 3] metres, one position per Gaussian
    pad: np.ndarray,  # [N] metres each position's box growth
    opacity: np.ndarray,  # [N] in [0, 1]
    probs: np.ndarray,  # [N, C] classifier softmax
    class_names: list[str],
    options: ExtractOptions | None = None,
    views: ViewStack | None = None,
) -> list[ObjectInstance]:
    """Instances of every non-structure class, ids 0.. by class id then decreasing size.

    ``views``: the run's renders; with them (and ``options.join_gaps``) flat coplanar
    instances of a class whose gap no view observed are one (:mod:`sgtool.objects.gaps`).
    ``members`` of each instance index the input Gaussians.
    """
    options = options or ExtractOptions()
    options.check()
    means = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pad_all = np.asarray(pad, dtype=np.float64).reshape(-1)
    labels = probs.argmax(1) if len(probs) else np.zeros(0, dtype=np.int64)
    keep = np.asarray(opacity) >= options.min_opacity
    skip = structure_ids(class_names, options.structure)
    structure = means[keep & np.isin(labels, sorted(skip))] if options.support else None
    out: list[ObjectInstance] = []
    for c in range(probs.shape[1]):
        if c in skip:
            continue
        idx = np.nonzero(keep & (labels == c))[0]
        if len(idx) < options.min_gaussians:
            continue
        parts = split(means[idx], options.method, options.eps, options.min_part)
        n_parts = int(parts.max()) + 1 if len(parts) else 0
        q = options.trim
        boxes = [
            tuple(np.quantile(means[idx[parts == k]], [q, 1 - q], axis=0)) for k in range(n_parts)
        ]
        group = _merge_touching(boxes, options.eps)
        found = [idx[np.isin(parts, np.nonzero(group == g)[0])] for g in np.unique(group)]
        found = [m for m in found if len(m) >= options.min_gaussians]
        if views is not None and options.join_gaps and len(found) > 1:
            found = join_unseen_gaps(means, found, c, views, GapOptions(trim=options.trim))
        found = sorted(found, key=len)[::-1]
        for members in found:
            name = class_names[c] if c < len(class_names) else f"class_{c}"
            out.append(
                _instance(len(out), c, name, members, means, pad_all, probs, structure, options)
            )
    return out


def _instance(
    i: int,
    c: int,
    name: str,
    members: np.ndarray,
    means: np.ndarray,
    pad_all: np.ndarray,
    probs: np.ndarray,
    structure: np.ndarray | None,
    options: ExtractOptions,
) -> ObjectInstance:
    """One instance from its Gaussians ``members`` (see the module docstring)."""
    pts = means[members]
    pad = pad_all[members]
    normals = point_normals(pts) if options.tangent_pad else None
    if structure is not None:
        extra, _ = support_points(pts, structure, options.support_options(), options.trim)
        if len(extra):
            reps = len(extra) // len(pts)
            pts = np.concatenate([pts, extra])
            pad = np.concatenate([pad, np.tile(pad, reps)])
            if normals is not None:
                normals = np.concatenate([normals, np.tile(normals, (reps, 1))])
    aabb = aabb_of(pts, pad, options.trim, normals)
    return ObjectInstance(
        id=i,
        class_id=c,
        class_name=name,
        centroid=aabb.centre,
        aabb=aabb,
        obb=obb_of(pts, pad, options.trim, normals),
        num_gaussians=len(members),
        confidence=float(probs[members, c].mean()),
        members=members,
    )
