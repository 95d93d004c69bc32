"""Which points of a surface a run's cameras saw: in a view's image, in front of it, and not
hidden behind the surface itself (docs/compare.md, "seen part").

A point p is seen by view k (camera-to-world ``c2w[k]``) when it projects inside the image with
z > 0 and its distance from the camera centre is at most the ray-cast distance to ``mesh``
through its pixel plus ``tol_m`` (pixel centres at integer (u, v), as everywhere in sgtool).
"""

from __future__ import annotations

import numpy as np

from sgtool.export.meshio import MeshData, to_open3d_tensor
from sgtool.geometry.camera import Camera

#: views sampled at most (evenly over the trajectory) and the ray-cast image width at most
MAX_VIEWS = 60
MAX_WIDTH = 80


def seen_mask(
    points: np.ndarray,  # [S, 3] metres, in the mesh's frame
    mesh: MeshData,
    camera: Camera,
    c2w: np.ndarray,  # [T, 4, 4] camera-to-world, in the mesh's frame
    *,
    tol_m: float = 0.03,
    max_depth_m: float | None = None,
) -> np.ndarray:
    """[S] bool: the points of ``mesh`` that at least one of the views sees."""
    import open3d as o3d
    import open3d.core as o3c

    c2w = np.asarray(c2w, dtype=np.float64).reshape(-1, 4, 4)
    seen = np.zeros(len(points), dtype=bool)
    if len(c2w) == 0 or len(points) == 0:
        return seen
    if len(c2w) > MAX_VIEWS:
        c2w = c2w[np.linspace(0, len(c2w) - 1, MAX_VIEWS).round().astype(int)]
    cam = camera.scaled(MAX_WIDTH / camera.width) if camera.width > MAX_WIDTH else camera
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(to_open3d_tensor(mesh))
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    dirs_cam = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u, float)], -1)
    dirs_cam /= np.linalg.norm(dirs_cam, axis=-1, keepdims=True)
    for pose in c2w:
        rot, centre = pose[:3, :3], pose[:3, 3]
        dirs = dirs_cam.reshape(-1, 3) @ rot.T
        rays = np.concatenate([np.broadcast_to(centre, dirs.shape), dirs], 1).astype(np.float32)
        t_hit = scene.cast_rays(o3c.Tensor(rays))["t_hit"].numpy().reshape(cam.height, cam.width)
        p_cam = (points - centre) @ rot  # world -> camera: R^T (p - c)
        z = p_cam[:, 2]
        front = z > 1e-6
        if max_depth_m is not None:
            front &= z <= max_depth_m
        idx = np.flatnonzero(front & ~seen)
        if idx.size == 0:
            continue
        pu = np.rint(cam.fx * p_cam[idx, 0] / z[idx] + cam.cx).astype(np.int64)
        pv = np.rint(cam.fy * p_cam[idx, 1] / z[idx] + cam.cy).astype(np.int64)
        inside = (pu >= 0) & (pu < cam.width) & (pv >= 0) & (pv < cam.height)
        idx, pu, pv = idx[inside], pu[inside], pv[inside]
        dist = np.linalg.norm(p_cam[idx], axis=1)
        seen[idx[dist <= t_hit[pv, pu] + tol_m]] = True
    return seen
