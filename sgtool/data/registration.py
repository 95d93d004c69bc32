"""Depth registration: depth measured by one camera, expressed in another camera's pixels.

Many recordings store depth in the depth camera's own frame (Azure Kinect / Orbbec MKV,
RealSense unaligned streams, ScanNet ``.sens``). Two ways to pair it with colour:

* :func:`register_depth` (``data.register_depth=true``, the default): reproject the depth into
  the colour camera. Each 2x2 block of depth pixels becomes two triangles, projected into the
  colour image and rasterised with perspective-correct depth and a z-buffer (the nearest surface
  wins), so the result has the colour image's resolution without sampling holes; triangles across
  a depth discontinuity are not drawn, so occluded areas (seen by colour, not by depth) stay 0.
* :func:`color_to_depth` (``data.register_depth=false``): keep the depth camera's frame and
  resample the colour at each depth pixel's projection; pixels whose surface is hidden from the
  colour camera, or outside its image, get invalid depth (0) and black colour.

Conventions (every function here):

* cameras are :class:`~sgtool.geometry.camera.Camera` intrinsics of the *raw* images, with
  OpenCV / Brown-Conrady distortion ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])`` (4, 5 or 8
  coefficients; 8 is OpenCV's rational model that the Azure Kinect uses) or None;
* pixel (u, v) has its centre at (u, v) (OpenCV);
* depth is z-depth in metres along the camera's optical axis, 0 = invalid;
* ``depth_to_color`` is the [4, 4] rigid transform taking a point in depth-camera coordinates
  to colour-camera coordinates (metres): ``X_color = T[:3, :3] @ X_depth + T[:3, 3]``.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from sgtool.errors import DataError
from sgtool.geometry.camera import Camera

#: fixed-point iterations when inverting the distortion (converges to ~1e-12 for real lenses)
_UNDISTORT_ITERATIONS = 20


def _coefficients(camera: Camera) -> np.ndarray:
    """Distortion as 8 OpenCV coefficients (k1, k2, p1, p2, k3, k4, k5, k6), zeros if none."""
    out = np.zeros(8, dtype=np.float64)
    d = camera.distortion
    if d:
        if len(d) not in (4, 5, 8):
            raise DataError(
                f"camera distortion has {len(d)} coefficients; expected 4, 5 or 8 "
                "(OpenCV k1, k2, p1, p2[, k3[, k4, k5, k6]])"
            )
        out[: len(d)] = d
    return out


def distort(x: np.ndarray, y: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Apply ``camera``'s Brown-Conrady distortion to normalised coordinates.

    Args:
        x, y: [...] ideal normalised image coordinates (X/Z, Y/Z).

    Returns:
        (xd, yd): [...] distorted normalised coordinates; pixel = (fx * xd + cx, fy * yd + cy).
    """
    k1, k2, p1, p2, k3, k4, k5, k6 = _coefficients(camera)
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def undistort(xd: np.ndarray, yd: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Invert :func:`distort` by fixed-point iteration (inverse of the lens model).

    Args:
        xd, yd: [...] distorted normalised coordinates ((u - cx) / fx, (v - cy) / fy).

    Returns:
        (x, y): [...] ideal normalised coordinates with ``distort(x, y) == (xd, yd)``.
    """
    k1, k2, p1, p2, k3, k4, k5, k6 = _coefficients(camera)
    x, y = xd.copy(), yd.copy()
    if not np.any(_coefficients(camera)):
        return x, y
    for _ in range(_UNDISTORT_ITERATIONS):
        r2 = x * x + y * y
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x = (xd - dx) / radial
        y = (yd - dy) / radial
    return x, y


@lru_cache(maxsize=8)
def pixel_rays(camera: Camera) -> np.ndarray:
    """Ideal normalised coordinates of every raw pixel centre.

    Returns:
        rays: [H, W, 2] float64 (x, y) with the point at depth z being ``z * (x, y, 1)``.
        Read-only (cached per camera).
    """
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height))
    x, y = undistort((u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, camera)
    rays = np.stack([x, y], axis=-1)
    rays.flags.writeable = False
    return rays


def project(points: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points into ``camera``'s raw (distorted) image.

    Args:
        points: [..., 3] metres in the camera's frame (z > 0 in front).

    Returns:
        (u, v): [...] pixel coordinates (NaN where z <= 0).
    """
    z = points[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = np.where(z > 1e-9, z, np.nan)
        xd, yd = distort(points[..., 0] / zs, points[..., 1] / zs, camera)
    return camera.fx * xd + camera.cx, camera.fy * yd + camera.cy


def _check(depth_m: np.ndarray, depth_camera: Camera, depth_to_color: np.ndarray) -> None:
    if depth_m.shape != (depth_camera.height, depth_camera.width):
        raise DataError(
            f"depth image is {depth_m.shape[1::-1]} (w, h) but the depth camera is "
            f"{depth_camera.width}x{depth_camera.height}; the recording's calibration does "
            "not match its depth stream"
        )
    if np.shape(depth_to_color) != (4, 4):
        raise DataError(
            f"depth_to_color must be a 4x4 matrix; got shape {np.shape(depth_to_color)}"
        )


def _depth_points_in_color(
    depth_m: np.ndarray, depth_camera: Camera, depth_to_color: np.ndarray
) -> np.ndarray:
    """[Hd, Wd, 3] float64 colour-frame points of every depth pixel (garbage where depth 0)."""
    rays = pixel_rays(depth_camera)
    z = depth_m.astype(np.float64)
    pts = np.empty(depth_m.shape + (3,), dtype=np.float64)
    pts[..., 0] = rays[..., 0] * z
    pts[..., 1] = rays[..., 1] * z
    pts[..., 2] = z
    T = np.asarray(depth_to_color, dtype=np.float64)
    return pts @ T[:3, :3].T + T[:3, 3]


def _zbuffer(shape: tuple[int, int], idx: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Nearest z per flat pixel index (0 where none); a minimum, so independent of order."""
    out = np.full(shape[0] * shape[1], np.inf, dtype=np.float64)
    np.minimum.at(out, idx, z)
    out[np.isinf(out)] = 0.0
    return out.reshape(shape)


def register_depth(
    depth_m: np.ndarray,  # [Hd, Wd] metres
    depth_camera: Camera,
    color_camera: Camera,
    depth_to_color: np.ndarray,  # [4, 4]
    *,
    max_edge_ratio: float = 0.05,
    max_triangle_px: int = 16,
) -> np.ndarray:
    """Reproject a depth image from the depth camera into the colour camera (z-buffered).

    Args:
        depth_m: [Hd, Wd] float depth in metres in the raw depth image, 0 = invalid; Hd, Wd
            equal ``depth_camera.height, width``.
        depth_camera: raw depth-image intrinsics with distortion.
        color_camera: raw colour-image intrinsics with distortion (the output grid).
        depth_to_color: [4, 4] depth-camera -> colour-camera rigid transform (metres).
        max_edge_ratio: a triangle of three neighbouring depth pixels is drawn only when its
            depths (in the colour frame) differ by at most this fraction of the nearest one;
            wider ones span a depth discontinuity and would smear foreground into background.
        max_triangle_px: triangles wider or taller than this many colour pixels are not drawn.

    Returns:
        depth: [Hc, Wc] float32 z-depth in metres in the colour camera's raw (distorted) image
        grid, 0 where no surface seen by the depth camera projects (occlusion shadows, outside
        the depth camera's view). Where surfaces overlap the nearest wins. Pixels not covered by
        any triangle (isolated depth pixels, the edge of the valid area) take the nearest
        depth pixel that projects to them.

    Example:
        >>> cam = Camera(8, 6, 5.0, 5.0, 3.5, 2.5)
        >>> d = register_depth(np.full((6, 8), 2.0), cam, cam, np.eye(4))
        >>> bool(np.allclose(d, 2.0))
        True
    """
    _check(depth_m, depth_camera, depth_to_color)
    Hc, Wc = color_camera.height, color_camera.width
    pts = _depth_points_in_color(depth_m, depth_camera, depth_to_color)
    zc = pts[..., 2]
    valid = (depth_m > 0) & np.isfinite(depth_m) & (zc > 1e-6)
    u, v = project(pts, color_camera)
    valid &= np.isfinite(u) & np.isfinite(v)
    inv_z = np.where(valid, 1.0 / np.where(valid, zc, 1.0), 0.0)

    # triangles (a, b, c) and (b, d, c) of every 2x2 block: a=(r, c), b=(r, c+1), c=(r+1, c),
    # d=(r+1, c+1); vertex index arrays into the flattened depth image
    Hd, Wd = depth_m.shape
    grid = np.arange(Hd * Wd).reshape(Hd, Wd)
    a, b = grid[:-1, :-1].ravel(), grid[:-1, 1:].ravel()
    c, d = grid[1:, :-1].ravel(), grid[1:, 1:].ravel()
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])
    vf, uf, vvf, zf = valid.ravel(), u.ravel(), v.ravel(), zc.ravel()
    tris = tris[vf[tris[:, 0]] & vf[tris[:, 1]] & vf[tris[:, 2]]]
    tz = zf[tris]
    zmin = np.minimum(np.minimum(tz[:, 0], tz[:, 1]), tz[:, 2])
    zmax = np.maximum(np.maximum(tz[:, 0], tz[:, 1]), tz[:, 2])
    tris = tris[(zmax - zmin) <= max_edge_ratio * zmin]
    tu, tv, tw = uf[tris], vvf[tris], inv_z.ravel()[tris]  # [T, 3] each
    u0 = np.ceil(np.minimum(np.minimum(tu[:, 0], tu[:, 1]), tu[:, 2])).astype(np.int64)
    v0 = np.ceil(np.minimum(np.minimum(tv[:, 0], tv[:, 1]), tv[:, 2])).astype(np.int64)
    u1 = np.floor(np.maximum(np.maximum(tu[:, 0], tu[:, 1]), tu[:, 2])).astype(np.int64)
    v1 = np.floor(np.maximum(np.maximum(tv[:, 0], tv[:, 1]), tv[:, 2])).astype(np.int64)
    x0, x1, x2 = tu[:, 0], tu[:, 1], tu[:, 2]
    y0, y1, y2 = tv[:, 0], tv[:, 1], tv[:, 2]
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    ok = (u1 - u0 < max_triangle_px) & (v1 - v0 < max_triangle_px) & (np.abs(area) > 1e-12)
    ok &= (u1 >= 0) & (v1 >= 0) & (u0 < Wc) & (v0 < Hc)
    keep = np.flatnonzero(ok)
    x0, x1, x2, y0, y1, y2, area = (a[keep] for a in (x0, x1, x2, y0, y1, y2, area))
    u0, v0, tw = u0[keep], v0[keep], tw[keep]
    bw, bh = u1[keep] - u0, v1[keep] - v0  # bounding box size - 1 (pixel centres inside)
    # the pixel centres of every bounding box, one offset (du, dv) at a time over the
    # triangles whose box is that large (most are a few pixels, so few triangles per offset)
    frag_idx, frag_z = [], []
    eps = 1e-9
    for dv in range(int(bh.max(initial=-1)) + 1):
        rows = np.flatnonzero(bh >= dv)
        for du in range(int(bw[rows].max(initial=-1)) + 1):
            sel = rows[bw[rows] >= du]
            p = (u0[sel] + du).astype(np.float64)
            q = (v0[sel] + dv).astype(np.float64)
            s0, t0 = x0[sel], y0[sel]
            w1 = ((p - s0) * (y2[sel] - t0) - (x2[sel] - s0) * (q - t0)) / area[sel]
            w2 = ((x1[sel] - s0) * (q - t0) - (p - s0) * (y1[sel] - t0)) / area[sel]
            w0 = 1.0 - w1 - w2
            inside = (w0 >= -eps) & (w1 >= -eps) & (w2 >= -eps)
            inside &= (p >= 0) & (p < Wc) & (q >= 0) & (q < Hc)
            if not inside.any():
                continue
            sw = tw[sel[inside]]
            iz = w0[inside] * sw[:, 0] + w1[inside] * sw[:, 1] + w2[inside] * sw[:, 2]
            frag_idx.append(q[inside].astype(np.int64) * Wc + p[inside].astype(np.int64))
            frag_z.append(1.0 / iz)
    empty = np.zeros(0)
    out = _zbuffer(
        (Hc, Wc),
        np.concatenate(frag_idx) if frag_idx else empty.astype(np.int64),
        np.concatenate(frag_z) if frag_z else empty,
    )
    # fill: single depth pixels splatted to their nearest colour pixel, only where no triangle
    pu, pv = np.rint(u[valid]).astype(np.int64), np.rint(v[valid]).astype(np.int64)
    inb = (pu >= 0) & (pu < Wc) & (pv >= 0) & (pv < Hc)
    splat = _zbuffer((Hc, Wc), pv[inb] * Wc + pu[inb], zc[valid][inb])
    out = np.where(out > 0, out, splat)
    return out.astype(np.float32)


def color_to_depth(
    rgb: np.ndarray,  # [Hc, Wc, 3]
    depth_m: np.ndarray,  # [Hd, Wd] metres
    depth_camera: Camera,
    color_camera: Camera,
    depth_to_color: np.ndarray,  # [4, 4]
    *,
    occlusion_ratio: float = 0.02,
) -> tuple[np.ndarray, np.ndarray]:
    """Resample colour into the depth camera's frame (``data.register_depth=false``).

    Args:
        rgb: [Hc, Wc, 3] colour of the raw colour image (any float or uint8 dtype).
        depth_m: [Hd, Wd] depth in metres in the raw depth image, 0 = invalid.
        depth_camera, color_camera, depth_to_color: as :func:`register_depth`.
        occlusion_ratio: a depth pixel whose surface lies more than this fraction behind the
            nearest surface the colour camera sees along the same ray is occluded for colour.

    Returns:
        (rgb_d, depth_d): [Hd, Wd, 3] colour (bilinear, rgb's dtype) and [Hd, Wd] float32
        metres on the raw depth grid; where the colour camera cannot see the depth pixel's
        surface (occluded, outside its image, no depth) the colour is 0 and the depth 0.
    """
    _check(depth_m, depth_camera, depth_to_color)
    if rgb.shape[:2] != (color_camera.height, color_camera.width):
        raise DataError(
            f"colour image is {rgb.shape[1]}x{rgb.shape[0]} but the colour camera is "
            f"{color_camera.width}x{color_camera.height}"
        )
    pts = _depth_points_in_color(depth_m, depth_camera, depth_to_color)
    zc = pts[..., 2]
    u, v = project(pts, color_camera)
    Hc, Wc = rgb.shape[:2]
    valid = (depth_m > 0) & np.isfinite(u) & np.isfinite(v)
    valid &= (u > -0.5) & (u < Wc - 0.5) & (v > -0.5) & (v < Hc - 0.5)
    seen = register_depth(depth_m, depth_camera, color_camera, depth_to_color)
    pu = np.clip(np.rint(np.nan_to_num(u)), 0, Wc - 1).astype(np.int64)
    pv = np.clip(np.rint(np.nan_to_num(v)), 0, Hc - 1).astype(np.int64)
    front = seen[pv, pu].astype(np.float64)
    valid &= ~((front > 0) & (zc > front * (1.0 + occlusion_ratio)))
    map_u = np.where(valid, u, -1.0).astype(np.float32)
    map_v = np.where(valid, v, -1.0).astype(np.float32)
    src = rgb if rgb.dtype != np.float64 else rgb.astype(np.float32)
    out = cv2.remap(src, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out[~valid] = 0
    depth = np.where(valid, depth_m, 0.0).astype(np.float32)
    return out.astype(rgb.dtype, copy=False), depth
