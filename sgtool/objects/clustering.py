"""Split a point set into spatially separate parts.

Two methods with one contract (``labels [N] int64``, -1 = noise / too small, parts numbered
0..K-1 by decreasing size):

    dbscan   Open3D's DBSCAN on the points (``eps`` neighbourhood, ``min_points`` core size)
    voxel    connected components (26-neighbourhood) of the occupied ``eps``-voxels
"""

from __future__ import annotations

import numpy as np

METHODS = ("dbscan", "voxel")


def _renumber_by_size(labels: np.ndarray, min_size: int) -> np.ndarray:
    """Drop parts smaller than ``min_size`` (-> -1); number the rest 0.. by decreasing size."""
    out = np.full(len(labels), -1, dtype=np.int64)
    valid = labels >= 0
    if not valid.any():
        return out
    ids, counts = np.unique(labels[valid], return_counts=True)
    order = np.lexsort((ids, -counts))  # biggest first, ties by id (deterministic)
    new = np.full(int(ids.max()) + 1, -1, dtype=np.int64)
    k = 0
    for j in order:
        if counts[j] >= min_size:
            new[ids[j]] = k
            k += 1
    out[valid] = new[labels[valid]]
    return out


def dbscan(points: np.ndarray, eps: float, min_points: int = 5, min_size: int = 1) -> np.ndarray:
    """Open3D DBSCAN of ``points`` [N, 3] (metres); parts with < ``min_size`` points -> -1."""
    import open3d as o3d

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    labels = np.asarray(pcd.cluster_dbscan(eps=eps, min_points=min_points), dtype=np.int64)
    return _renumber_by_size(labels, min_size)


def voxel_components(points: np.ndarray, eps: float, min_size: int = 1) -> np.ndarray:
    """Connected components of the ``eps``-sized voxels that hold points (26-neighbourhood).

    Pure numpy: label propagation (min over neighbours) with pointer jumping until stable.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    ijk = np.floor((points - points.min(0)) / eps).astype(np.int64) + 1
    dims = ijk.max(0) + 2
    keys = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    vox, inverse = np.unique(keys, return_inverse=True)  # sorted voxel keys
    # edges to the 13 "forward" neighbours (the other 13 are their reverses)
    offs = [
        (dx, dy, dz)
        for dx in (-1, 0, 1)
        for dy in (-1, 0, 1)
        for dz in (-1, 0, 1)
        if (dx, dy, dz) > (0, 0, 0)
    ]
    src, dst = [], []
    for dx, dy, dz in offs:
        nk = vox + (dx * dims[1] + dy) * dims[2] + dz
        j = np.searchsorted(vox, nk)
        j = np.minimum(j, len(vox) - 1)
        hit = vox[j] == nk
        src.append(np.nonzero(hit)[0])
        dst.append(j[hit])
    a = np.concatenate(src)
    b = np.concatenate(dst)
    lab = np.arange(len(vox))
    while True:
        m = np.minimum(lab[a], lab[b])
        new = lab.copy()
        np.minimum.at(new, a, m)
        np.minimum.at(new, b, m)
        new = new[new]  # pointer jumping
        if np.array_equal(new, lab):
            break
        lab = new
    return _renumber_by_size(lab[inverse], min_size)


def split(points: np.ndarray, method: str, eps: float, min_size: int) -> np.ndarray:
    """Dispatch to :func:`dbscan` or :func:`voxel_components` (see the module docstring)."""
    if method == "dbscan":
        return dbscan(points, eps, min_points=5, min_size=min_size)
    if method == "voxel":
        return voxel_components(points, eps, min_size=min_size)
    raise ValueError(f"unknown clustering method {method!r}")
