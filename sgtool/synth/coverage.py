"""Which parts of the room a camera path saw: the check behind ``--novel-placement near``.

A held-out "near" view is meant to look at what the path mapped. Small turns and moves still
let it peek past the path's field of view (a strip of ceiling above a path that never looks
up, a wall beyond the path's last yaw), and no map of the path can be right there. The
writer therefore keeps a candidate near view only if nearly all its surface points were seen
by some path frame: a point is seen by a frame when it projects inside that frame and its
depth there matches the frame's depth (so occluded points do not count).
"""

from __future__ import annotations

import numpy as np

from sgtool.geometry.camera import Camera
from sgtool.synth.render import RoomRenderer

#: rendering step of the check in pixels (every 4th pixel in x and y)
COVERAGE_STEP = 4
#: depth agreement for "this frame saw the point": 2 cm + 1 % of the depth
DEPTH_TOL_M, DEPTH_TOL_REL = 0.02, 0.01


class PathCoverage:
    """The path's depth maps at a reduced resolution, and the fraction of a view they saw.

    Args:
        renderer: the room's ray caster.
        camera: the full-size camera of the path and the views.
        path_c2w: [N, 4, 4] camera-to-world poses of the path (OpenCV axes).
    """

    def __init__(self, renderer: RoomRenderer, camera: Camera, path_c2w: np.ndarray) -> None:
        self.renderer = renderer
        self.camera = camera.scaled(1.0 / COVERAGE_STEP)
        self.w2c = np.linalg.inv(np.asarray(path_c2w, dtype=np.float64))  # [N, 4, 4]
        self.depths = np.stack(
            [renderer.render(self.camera, c2w)[1] for c2w in path_c2w]
        )  # [N, h, w]

    def seen_fraction(self, c2w: np.ndarray) -> float:
        """Fraction in [0, 1] of the view's surface points (pixels with a hit, at the reduced
        resolution) that some path frame saw; 1.0 for a view that sees nothing."""
        cam = self.camera
        depth = self.renderer.render(cam, c2w)[1]
        v, u = np.nonzero(depth > 0)
        if len(u) == 0:
            return 1.0
        z = depth[v, u].astype(np.float64)
        pc = np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z], 1)
        pw = pc @ np.asarray(c2w[:3, :3]).T + np.asarray(c2w[:3, 3])
        seen = np.zeros(len(pw), dtype=bool)
        h, w = self.depths.shape[1:]
        for w2c, dk in zip(self.w2c, self.depths, strict=True):
            q = pw @ w2c[:3, :3].T + w2c[:3, 3]
            front = q[:, 2] > 1e-6
            qz = np.where(front, q[:, 2], 1.0)
            uk = np.rint(q[:, 0] / qz * cam.fx + cam.cx).astype(np.int64)
            vk = np.rint(q[:, 1] / qz * cam.fy + cam.cy).astype(np.int64)
            inside = front & (uk >= 0) & (uk < w) & (vk >= 0) & (vk < h)
            zk = np.zeros(len(q))
            zk[inside] = dk[vk[inside], uk[inside]]
            tol = DEPTH_TOL_M + DEPTH_TOL_REL * qz
            seen |= inside & (zk > 0) & (np.abs(zk - q[:, 2]) < tol)
        return float(seen.mean())
