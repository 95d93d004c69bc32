"""Which ground-truth objects a run saw.

An object's surface is the GT mesh's triangles of its class whose centre lies in its box.
``samples`` points are drawn on it (area-weighted, seeded). A sample is observed when, for at
least one of the run's frames, it projects inside the image, lies in front of the camera, and
the ray from the camera centre to it first meets the GT mesh within ``tol_m`` of it (so
occluded samples and back faces do not count). The object is *seen* when the box of its
observed samples covers at least ``SEEN_EXTENT`` (50 %) of the object's box, both boxes
grown by ``tol_m`` on every side (so a picture's flat front still has a volume): the run
observed enough of it to bound it. (The share of observed samples is a poor test: faces
against the floor or a wall, or under a bed, are never visible from anywhere, so a bed the
run circled has about half its surface observed, while a picture seen to 40 % of its width
passes a 30 % share test but no box can match it.)
"""

from __future__ import annotations

import numpy as np

from sgtool.export.meshio import MeshData
from sgtool.geometry.camera import Camera
from sgtool.objects.schema import ObjectInstance

SEEN_EXTENT = 0.5
SAMPLES = 1000
TOL_M = 0.02


def object_triangles(mesh: MeshData, obj: ObjectInstance, grow_m: float = 1e-3) -> np.ndarray:
    """[K] indices of the triangles of ``mesh`` that make up ``obj`` (class + box test)."""
    f = mesh.faces
    centre = mesh.vertices[f].mean(1)
    inside = np.all((centre >= obj.aabb.min - grow_m) & (centre <= obj.aabb.max + grow_m), 1)
    if mesh.labels is not None:
        lab = mesh.labels[f]
        inside &= (lab == obj.class_id).sum(1) >= 2
    return np.nonzero(inside)[0]


def surface_samples(
    mesh: MeshData, tri: np.ndarray, n: int, rng: np.random.Generator
) -> np.ndarray:
    """[n, 3] area-weighted uniform samples on triangles ``tri`` of ``mesh`` (empty if none)."""
    if len(tri) == 0:
        return np.zeros((0, 3))
    v = mesh.vertices[mesh.faces[tri]]  # [K, 3, 3]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    if not area.sum() > 0:
        return np.zeros((0, 3))
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1.0 - s, s * (1.0 - r2), s * r2], 1)
    return np.einsum("nk,nkc->nc", w, v[pick])


def observed_mask(
    points: np.ndarray,  # [S, 3] metres, on the surface of ``mesh``
    mesh: MeshData,
    camera: Camera,
    c2w: np.ndarray,  # [T, 4, 4]
    tol_m: float = TOL_M,
) -> np.ndarray:
    """[S] bool: the point is inside some view's image, in front of it, and the first surface
    of ``mesh`` on the ray from that camera centre to it lies within ``tol_m`` of it."""
    import open3d as o3d
    import open3d.core as o3c

    from sgtool.export.meshio import to_open3d_tensor

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(to_open3d_tensor(mesh))
    allp = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    seen = np.zeros(len(allp), dtype=bool)
    for pose in np.asarray(c2w, dtype=np.float64).reshape(-1, 4, 4):
        w2c = np.linalg.inv(pose)
        pc = allp @ w2c[:3, :3].T + w2c[:3, 3]
        z = pc[:, 2]
        ok = z > 0.05
        u = camera.fx * pc[:, 0] / np.where(ok, z, 1) + camera.cx
        v = camera.fy * pc[:, 1] / np.where(ok, z, 1) + camera.cy
        ok &= (u >= -0.5) & (u <= camera.width - 0.5) & (v >= -0.5) & (v <= camera.height - 0.5)
        ok &= ~seen
        idx = np.nonzero(ok)[0]
        if len(idx) == 0:
            continue
        origin = pose[:3, 3]
        d = allp[idx] - origin
        dist = np.linalg.norm(d, axis=1)
        rays = np.concatenate([np.broadcast_to(origin, d.shape), d / dist[:, None]], 1)
        hit = scene.cast_rays(o3c.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        seen[idx[hit >= dist - tol_m]] = True
    return seen


def observed_extents(
    objects: list[ObjectInstance],
    mesh: MeshData,
    camera: Camera,
    c2w: np.ndarray,  # [T, 4, 4]
    *,
    samples: int = SAMPLES,
    tol_m: float = TOL_M,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Per object [G]: the share (0..1) of its box covered by the box of its observed samples
    (both grown by ``tol_m``; 0 when none is observed), and the share of its samples observed."""
    rng = np.random.default_rng(seed)
    pts = [surface_samples(mesh, object_triangles(mesh, o), samples, rng) for o in objects]
    owner = np.concatenate([np.full(len(p), i) for i, p in enumerate(pts)]).astype(np.int64)
    allp = np.concatenate(pts) if pts else np.zeros((0, 3))
    seen = observed_mask(allp, mesh, camera, c2w, tol_m)
    extent = np.zeros(len(objects))
    share = np.zeros(len(objects))
    for i, o in enumerate(objects):
        m = owner == i
        share[i] = seen[m].mean() if m.any() else 0.0
        obs = allp[m & seen]
        if len(obs) == 0:
            continue
        full = np.maximum(o.aabb.max - o.aabb.min, 0.0) + 2 * tol_m
        part = np.minimum(obs.max(0), o.aabb.max) - np.maximum(obs.min(0), o.aabb.min)
        extent[i] = float(np.prod(np.clip(part + 2 * tol_m, 0.0, None) / full))
    return extent, share
