"""Per-frame features for loop closure: ORB keypoints with depth and a downscaled point cloud
with normals and colours. Pure functions of the images (deterministic)."""

from __future__ import annotations

import math

import numpy as np

from sgtool.geometry.camera import Camera

#: a keypoint's depth is trusted when its 3x3 neighbourhood is valid and spans at most this
#: share of the depth (no depth edge under the keypoint)
EDGE_RELATIVE = 0.05


def to_gray_u8(rgb: np.ndarray) -> np.ndarray:
    """[H, W, 3] float in [0, 1] (or uint8) -> [H, W] uint8 luminance."""
    import cv2

    if rgb.dtype != np.uint8:
        rgb = (np.clip(np.nan_to_num(rgb, nan=0.0), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def orb_with_depth(
    rgb: np.ndarray,
    depth: np.ndarray,
    camera: Camera,
    *,
    num_features: int = 500,
    min_width: int = 320,
    fast_threshold: int = 10,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ORB keypoints, their camera-frame 3D positions and descriptors.

    Args:
        rgb: [H, W, 3] float32 in [0, 1].
        depth: [H, W] float32 metres, 0 = invalid.
        camera: intrinsics of these images.
        num_features: ORB's feature budget.
        min_width: images narrower than this are upsampled by an integer factor first.
        fast_threshold: FAST threshold in grey levels.

    Returns:
        keypoints [M, 2] float32 (x, y) pixels of the input image, xyz [M, 3] float32 metres
        (NaN where the depth is invalid or on a depth edge), descriptors [M, 32] uint8.
    """
    import cv2

    gray = to_gray_u8(rgb)
    h, w = gray.shape
    factor = max(1, math.ceil(min_width / w)) if w < min_width else 1
    if factor > 1:
        gray = cv2.resize(gray, (w * factor, h * factor), interpolation=cv2.INTER_LINEAR)
    orb = cv2.ORB_create(
        nfeatures=int(num_features),
        scaleFactor=1.2,
        nlevels=8,
        edgeThreshold=31,
        patchSize=31,
        fastThreshold=int(fast_threshold),
    )
    kps, desc = orb.detectAndCompute(gray, None)
    if desc is None or not kps:
        return (
            np.zeros((0, 2), np.float32),
            np.zeros((0, 3), np.float32),
            np.zeros((0, 32), np.uint8),
        )
    pts = np.array([k.pt for k in kps], dtype=np.float64)
    pts = (pts + 0.5) / factor - 0.5  # pixel centres at integers in both images
    xi = np.clip(np.rint(pts[:, 0]).astype(np.int64), 0, w - 1)
    yi = np.clip(np.rint(pts[:, 1]).astype(np.int64), 0, h - 1)
    kernel = np.ones((3, 3), np.uint8)
    d_min = cv2.erode(depth, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0.0)
    d_max = cv2.dilate(depth, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0.0)
    d = depth[yi, xi].astype(np.float64)
    ok = (d_min[yi, xi] > 0) & (d_max[yi, xi] - d_min[yi, xi] <= EDGE_RELATIVE * d)
    xyz = np.full((len(pts), 3), np.nan, dtype=np.float64)
    xyz[ok, 0] = (pts[ok, 0] - camera.cx) / camera.fx * d[ok]
    xyz[ok, 1] = (pts[ok, 1] - camera.cy) / camera.fy * d[ok]
    xyz[ok, 2] = d[ok]
    return pts.astype(np.float32), xyz.astype(np.float32), np.ascontiguousarray(desc, np.uint8)


def backproject_cloud(
    rgb: np.ndarray, depth: np.ndarray, camera: Camera, max_points: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A regular pixel-grid sample of the valid depth, back-projected, with normals.

    Args:
        rgb: [H, W, 3] float32 in [0, 1].
        depth: [H, W] float32 metres, 0 = invalid.
        camera: intrinsics of these images.
        max_points: at most this many points.

    Returns:
        points [N, 3], normals [N, 3] (unit, facing the camera; Open3D's 16-nearest-neighbour
        plane fit) and colours [N, 3], all float32, camera frame.
    """
    import open3d as o3d

    valid = depth > 0
    n_valid = int(valid.sum())
    if n_valid == 0:
        z = np.zeros((0, 3), np.float32)
        return z, z.copy(), z.copy()
    stride = max(1, math.ceil(math.sqrt(n_valid / max_points)))
    grid = np.zeros_like(valid)
    grid[stride // 2 :: stride, stride // 2 :: stride] = True
    vs, us = np.nonzero(valid & grid)
    if len(vs) > max_points:
        keep = np.unique(np.rint(np.linspace(0, len(vs) - 1, max_points)).astype(np.int64))
        vs, us = vs[keep], us[keep]
    d = depth[vs, us].astype(np.float64)
    pts = np.stack([(us - camera.cx) / camera.fx * d, (vs - camera.cy) / camera.fy * d, d], axis=1)
    cols = np.asarray(rgb, dtype=np.float32)[vs, us]
    if cols.dtype != np.float32 or cols.max(initial=0) > 1.0:
        cols = cols.astype(np.float32) / 255.0
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if len(pts) >= 3:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=16))
        pcd.orient_normals_towards_camera_location(np.zeros(3))
        normals = np.asarray(pcd.normals)
    else:
        normals = -pts / np.maximum(np.linalg.norm(pts, axis=1, keepdims=True), 1e-9)
    return (
        pts.astype(np.float32),
        normals.astype(np.float32),
        np.clip(cols, 0.0, 1.0).astype(np.float32),
    )
