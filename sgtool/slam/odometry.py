"""Frame-to-frame RGB-D odometry with Open3D: the tracker's geometric initial guess and the
classical peer of ``sgtool bench slam --peer open3d``.

Both functions take frames as numpy arrays (colour [H, W, 3] float32 in [0, 1], depth [H, W]
float32 metres, 0 = invalid) and return the rigid motion ``T`` that maps points of the
*source* camera frame into the *target* camera frame (so ``c2w_source = c2w_target @ T``).
Open3D is imported inside the functions (``import sgtool`` never needs it).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from sgtool.geometry.camera import Camera

#: held while an odometry runs with Open3D limited to one thread (a process-wide setting),
#: so the read-ahead thread (sgtool/slam/prefetch.py) and the main thread never interleave
_SINGLE_THREAD = threading.Lock()


@dataclass
class OdometryResult:
    ok: bool  # the solver converged with enough correspondences
    source_to_target: np.ndarray  # [4, 4] float64, metres
    fitness: float = 0.0  # share of source pixels with a correspondence (tensor API), 0..1
    inlier_rmse: float = 0.0  # residual RMSE of the correspondences (tensor API)


def rgbd_odometry(
    src_rgb: np.ndarray,  # [H, W, 3] float32 [0, 1]
    src_depth_m: np.ndarray,  # [H, W] float32 metres, 0 = invalid
    dst_rgb: np.ndarray,  # [H, W, 3]
    dst_depth_m: np.ndarray,  # [H, W]
    camera: Camera,
    init: np.ndarray | None = None,  # [4, 4] initial source-to-target guess
    depth_max_m: float = 4.0,
    iterations: tuple[int, ...] = (10, 5, 3),  # per pyramid level, coarse to fine
    method: str = "hybrid",  # hybrid | point_to_plane | intensity
) -> OdometryResult:
    """Multi-scale RGB-D odometry, Open3D tensor API
    (``open3d.t.pipelines.odometry.rgbd_odometry_multi_scale``), run on one thread: with
    several, its float32 reductions differ run to run (~1e-7 m), which would break the bitwise
    determinism of SLAM runs; single-threaded it is bitwise repeatable.
    Coarse pyramid levels whose image would be under 16 pixels high are dropped.

    ``ok`` is False when Open3D raises (too few correspondences) or returns a non-finite
    transform; the transform is then ``init`` (or the identity).
    """
    import open3d as o3d
    import open3d.core as o3c

    odo = o3d.t.pipelines.odometry
    methods = {
        "hybrid": odo.Method.Hybrid,
        "point_to_plane": odo.Method.PointToPlane,
        "intensity": odo.Method.Intensity,
    }
    init = np.eye(4) if init is None else np.asarray(init, dtype=np.float64)

    def rgbd(rgb: np.ndarray, depth: np.ndarray):
        c = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb, dtype=np.float32)))
        d = o3d.t.geometry.Image(
            o3c.Tensor(np.ascontiguousarray(depth, dtype=np.float32)[..., None])
        )
        return o3d.t.geometry.RGBDImage(c, d)

    levels = list(iterations)  # drop coarse levels whose image would be under 16 px high
    while len(levels) > 1 and min(src_depth_m.shape) / 2 ** (len(levels) - 1) < 16:
        levels = levels[1:]
    crit = [odo.OdometryConvergenceCriteria(int(n)) for n in levels]
    src, dst = rgbd(src_rgb, src_depth_m), rgbd(dst_rgb, dst_depth_m)
    with _SINGLE_THREAD:  # the limit is process-wide: one odometry at a time may set it
        threads = o3d.utility.get_max_threads()
        o3d.utility.set_max_threads(1)  # its parallel float32 reductions vary run to run
        try:
            res = odo.rgbd_odometry_multi_scale(
                src, dst, o3c.Tensor(camera.K), o3c.Tensor(init), 1.0, float(depth_max_m),
                crit, methods[method],
            )  # fmt: skip
        except RuntimeError:
            return OdometryResult(False, init.copy())
        finally:
            o3d.utility.set_max_threads(threads)
    t = res.transformation.numpy().astype(np.float64)
    if not np.isfinite(t).all():
        return OdometryResult(False, init.copy())
    return OdometryResult(True, t, float(res.fitness), float(res.inlier_rmse))


def legacy_rgbd_odometry(
    src_rgb: np.ndarray,  # [H, W, 3] float32 [0, 1]
    src_depth_m: np.ndarray,  # [H, W] float32 metres
    dst_rgb: np.ndarray,
    dst_depth_m: np.ndarray,
    camera: Camera,
    depth_max_m: float = 4.0,
) -> OdometryResult:
    """Open3D's classic frame-to-frame RGB-D odometry (``compute_rgbd_odometry``, hybrid
    Jacobian, default ``OdometryOption``), as in ``shared/tools/o3d_odometry_baseline.py``."""
    import open3d as o3d

    odo = o3d.pipelines.odometry

    def rgbd(rgb: np.ndarray, depth: np.ndarray):
        c = o3d.geometry.Image(np.ascontiguousarray((rgb * 255.0 + 0.5).astype(np.uint8)))
        d = o3d.geometry.Image(np.ascontiguousarray(depth, dtype=np.float32))
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            c, d, depth_scale=1.0, depth_trunc=depth_max_m, convert_rgb_to_intensity=True
        )

    intr = o3d.camera.PinholeCameraIntrinsic(
        camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy
    )
    ok, t, _ = odo.compute_rgbd_odometry(
        rgbd(src_rgb, src_depth_m), rgbd(dst_rgb, dst_depth_m), intr, np.eye(4),
        odo.RGBDOdometryJacobianFromHybridTerm(), odo.OdometryOption(),
    )  # fmt: skip
    t = np.asarray(t, dtype=np.float64)
    if not ok or not np.isfinite(t).all():
        return OdometryResult(False, np.eye(4))
    return OdometryResult(True, t)
