"""Ray-cast rendering of the room with Open3D's RaycastingScene (headless, CPU)."""

from __future__ import annotations

import numpy as np

from sgtool.geometry.camera import Camera
from sgtool.synth.scene import Room


class RoomRenderer:
    """Renders colour, depth and exact per-pixel labels of a :class:`Room`."""

    def __init__(self, room: Room):
        import open3d as o3d

        self.room = room
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(room.vertices.astype(np.float32)),
            o3d.core.Tensor(room.triangles.astype(np.uint32)),
        )
        self._o3d = o3d
        self._dirs_cache: dict[Camera, np.ndarray] = {}

    def _camera_dirs(self, camera: Camera) -> np.ndarray:
        """[H*W, 3] ray directions in the camera frame with z = 1 (pixel centres at integers)."""
        if camera not in self._dirs_cache:
            u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
            d = np.stack(
                [(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u, float)],
                -1,
            )
            self._dirs_cache[camera] = d.reshape(-1, 3).astype(np.float32)
        return self._dirs_cache[camera]

    def render(self, camera: Camera, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render one view.

        Args:
            camera: pinhole intrinsics (no distortion).
            c2w: [4, 4] camera-to-world, OpenCV camera axes (x right, y down, z forward).

        Returns:
            rgb [H, W, 3] float32 in [0, 1], depth_m [H, W] float32 (z, 0 = no hit),
            labels [H, W] int64 class ids (-1 = no hit).
        """
        h, w = camera.height, camera.width
        d_cam = self._camera_dirs(camera)
        r = np.asarray(c2w[:3, :3], dtype=np.float32)
        t = np.asarray(c2w[:3, 3], dtype=np.float32)
        # d_world = d_cam @ r.T, written out to avoid multithreaded BLAS on tiny matrices
        d_world = d_cam[:, 0:1] * r[:, 0] + d_cam[:, 1:2] * r[:, 1] + d_cam[:, 2:3] * r[:, 2]
        rays = np.empty((len(d_cam), 6), dtype=np.float32)
        rays[:, :3] = t
        rays[:, 3:] = d_world
        ans = self._scene.cast_rays(self._o3d.core.Tensor(rays))
        t_hit = ans["t_hit"].numpy()  # = z depth since d_cam.z == 1
        hit = np.isfinite(t_hit)
        prim = ans["primitive_ids"].numpy()[hit].astype(np.int64)
        labels = np.full(h * w, -1, dtype=np.int64)
        labels[hit] = self.room.tri_labels[prim]
        depth = np.where(hit, t_hit, np.float32(0.0))
        rgb = np.zeros((h * w, 3), dtype=np.float32)
        if hit.any():
            dh = d_world[hit]
            pts = t + dh * t_hit[hit, None]
            n = ans["primitive_normals"].numpy()[hit]
            flip = np.einsum("nc,nc->n", n, dh) > 0
            n[flip] = -n[flip]
            base = None if self.room.tri_albedo is None else self.room.tri_albedo[prim]
            rgb[hit] = self.room.colors(pts, n, labels[hit], base)
        return rgb.reshape(h, w, 3), depth.reshape(h, w).astype(np.float32), labels.reshape(h, w)
