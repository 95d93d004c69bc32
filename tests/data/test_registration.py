"""Depth registration against an analytic scene seen by two cameras with a known extrinsic."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sgtool.data.registration import (
    color_to_depth,
    distort,
    pixel_rays,
    project,
    register_depth,
    undistort,
)
from sgtool.geometry.camera import Camera

DEPTH_CAM = Camera(160, 120, 120.0, 121.0, 79.6, 59.3, (0.1, -0.05, 0.001, -0.0005, 0.01))
COLOR_CAM = Camera(
    200, 150, 170.0, 169.0, 100.2, 74.8, (0.3, -0.1, 8e-4, 3e-4, 0.02, 0.25, -0.08, 0.015)
)


def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    return cv2.Rodrigues(np.radians([rx, ry, rz]))[0]


def _extrinsic() -> np.ndarray:
    """Depth -> colour: a 50 mm baseline and a small rotation."""
    T = np.eye(4)
    T[:3, :3] = _rotation(2.0, -1.0, 0.5)
    T[:3, 3] = (-0.05, 0.002, 0.004)
    return T


# the scene, in depth-camera coordinates: a tilted wall at ~3 m and a rectangle at 1 m
WALL_N = np.array([0.2, -0.1, -1.0]) / np.linalg.norm([0.2, -0.1, -1.0])
WALL_D = WALL_N @ np.array([0.0, 0.0, 3.0])
RECT_Z, RECT_X, RECT_Y = 1.0, (-0.3, 0.1), (-0.2, 0.2)


def _raycast(camera: Camera, to_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """z-depth and hit label (0 wall, 1 rectangle) of every raw pixel of ``camera`` placed at
    ``to_cam`` (depth-frame -> camera-frame transform)."""
    rays = pixel_rays(camera)
    R, t = to_cam[:3, :3], to_cam[:3, 3]
    dirs = np.concatenate([rays, np.ones(rays.shape[:2] + (1,))], -1) @ R  # = R^T d, [H, W, 3]
    origin = -R.T @ t
    s_wall = (WALL_D - WALL_N @ origin) / (dirs @ WALL_N)
    s_rect = (RECT_Z - origin[2]) / dirs[..., 2]
    hit = origin + s_rect[..., None] * dirs
    on_rect = (
        (hit[..., 0] >= RECT_X[0]) & (hit[..., 0] <= RECT_X[1])
        & (hit[..., 1] >= RECT_Y[0]) & (hit[..., 1] <= RECT_Y[1])
    )  # fmt: skip
    depth = np.where(on_rect, np.minimum(s_rect, s_wall), s_wall)
    return depth, on_rect.astype(np.int64)


def test_distortion_matches_opencv_and_inverts():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-0.6, 0.6, 500), rng.uniform(-0.45, 0.45, 500)
    for cam in (DEPTH_CAM, COLOR_CAM):
        pts = np.stack([x, y, np.ones_like(x)], 1)
        ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, np.array(cam.distortion))
        u, v = project(pts, cam)
        np.testing.assert_allclose(np.stack([u, v], 1), ref[:, 0], atol=1e-9)
        xd, yd = distort(x, y, cam)
        xu, yu = undistort(xd, yd, cam)
        np.testing.assert_allclose(xu, x, atol=1e-10)
        np.testing.assert_allclose(yu, y, atol=1e-10)


def test_identity_registration_returns_the_input():
    depth, _ = _raycast(DEPTH_CAM, np.eye(4))
    out = register_depth(depth.astype(np.float32), DEPTH_CAM, DEPTH_CAM, np.eye(4))
    np.testing.assert_allclose(out, depth, rtol=1e-6)


def test_registration_matches_the_colour_cameras_view():
    T = _extrinsic()
    depth_d, _ = _raycast(DEPTH_CAM, np.eye(4))
    truth, truth_rect = _raycast(COLOR_CAM, T)
    out = register_depth(depth_d.astype(np.float32), DEPTH_CAM, COLOR_CAM, T).astype(np.float64)

    # where the colour camera sees a surface the depth camera also sees, away from the
    # rectangle's outline (a pixel whose 3x3 neighbourhood is one surface), the registered depth
    # is the true one: the error a 0.02-pixel shift would cause on the tilted wall is ~0.1 mm
    same = cv2.erode(truth_rect.astype(np.uint8), np.ones((3, 3))) == truth_rect.astype(np.uint8)
    same &= cv2.dilate(truth_rect.astype(np.uint8), np.ones((3, 3))) == truth_rect.astype(np.uint8)
    both = same & (out > 0)
    assert both.sum() > 0.6 * out.size
    # pixels next to a hole may be filled by the nearest depth pixel's splat (up to half a pixel
    # off): their error is bounded by half the depth change to a neighbouring pixel
    near_hole = cv2.dilate((out == 0).astype(np.uint8), np.ones((3, 3))).astype(bool)
    err = np.abs(out - truth)
    assert err[both & ~near_hole].max() < 1e-4, err[both & ~near_hole].max()
    # (the splatted point lies within half a pixel of the centre along each axis)
    gu, gv = np.gradient(truth)[::-1]
    bound = 0.5 * (np.abs(gu) + np.abs(gv)) + 1e-4
    assert np.all(err[both & near_hole] <= bound[both & near_hole])

    # z-buffer: wherever the colour camera sees the rectangle, the registered depth is the
    # rectangle's (never the wall behind it)
    rect_inner = same & (truth_rect == 1)
    assert rect_inner.sum() > 500
    seen = rect_inner & (out > 0)
    assert np.all(err[seen] <= bound[seen])
    # (a hole may open at the outline's corners, where the depth pixels stop short of it)
    assert (rect_inner & (out == 0)).sum() <= 4

    # hole: wall pixels the colour camera sees but the depth camera does not (the rectangle's
    # shadow) stay 0. A wall pixel is in shadow when its 3D point projects into the depth image
    # onto the rectangle.
    rays = pixel_rays(COLOR_CAM)
    pts_c = np.concatenate([rays, np.ones(rays.shape[:2] + (1,))], -1) * truth[..., None]
    pts_d = (pts_c - T[:3, 3]) @ T[:3, :3]
    ud, vd = project(pts_d, DEPTH_CAM)
    ui = np.clip(np.rint(ud), 0, DEPTH_CAM.width - 1).astype(int)
    vi = np.clip(np.rint(vd), 0, DEPTH_CAM.height - 1).astype(int)
    depth_along = depth_d[vi, ui]
    shadow = (truth_rect == 0) & (pts_d[..., 2] > depth_along + 0.05)
    shadow_inner = cv2.erode(shadow.astype(np.uint8), np.ones((3, 3))).astype(bool)
    assert shadow_inner.sum() > 20
    assert np.all(out[shadow_inner] == 0)
    # inside the depth camera's view, the only other holes are one-pixel cracks on the
    # rectangle's outline (between its last depth pixel and the wall's first)
    inside = (ud > 1) & (ud < DEPTH_CAM.width - 2) & (vd > 1) & (vd < DEPTH_CAM.height - 2)
    near_shadow = cv2.dilate(shadow.astype(np.uint8), np.ones((5, 5))).astype(bool)
    holes = inside & (out == 0) & ~near_shadow
    outline = cv2.dilate(truth_rect.astype(np.uint8), np.ones((3, 3))) != cv2.erode(
        truth_rect.astype(np.uint8), np.ones((3, 3))
    )
    assert np.all(outline[holes])
    assert holes.sum() < 0.2 * outline.sum()


def test_rectangle_outline_is_placed_to_a_pixel():
    T = _extrinsic()
    depth_d, _ = _raycast(DEPTH_CAM, np.eye(4))
    _, truth_rect = _raycast(COLOR_CAM, T)
    out = register_depth(depth_d.astype(np.float32), DEPTH_CAM, COLOR_CAM, T)
    fg = (out > 0) & (out < 2.0)
    wrong = (out > 0) & (fg != truth_rect.astype(bool))
    # every pixel given the wrong surface touches the true outline (one pixel either side)
    edge = cv2.dilate(truth_rect.astype(np.uint8), np.ones((3, 3))) != cv2.erode(
        truth_rect.astype(np.uint8), np.ones((3, 3))
    )
    assert np.all(edge[wrong])
    # on average the outline moves inwards by at most half a depth pixel (the surface is drawn
    # up to its last depth pixel's centre): 0.5 * 170 / 120 colour pixels along the perimeter
    perimeter = edge.sum() / 2
    deficit = int(truth_rect.sum()) - int(fg.sum())
    assert 0 <= deficit < 0.5 * (170 / 120) * perimeter


def test_color_to_depth_samples_at_the_projection_and_drops_occluded_pixels():
    T = _extrinsic()
    depth_d, rect_d = _raycast(DEPTH_CAM, np.eye(4))
    H, W = COLOR_CAM.height, COLOR_CAM.width
    # colour that encodes its own pixel position (smooth, so bilinear sampling is exact)
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    rgb = np.stack([uu / W, vv / H, np.full_like(uu, 0.5)], -1)
    rgb_d, depth_out = color_to_depth(rgb, depth_d.astype(np.float32), DEPTH_CAM, COLOR_CAM, T)
    pts = np.concatenate([pixel_rays(DEPTH_CAM), np.ones((120, 160, 1))], -1) * depth_d[..., None]
    u, v = project(pts @ T[:3, :3].T + T[:3, 3], COLOR_CAM)
    ok = depth_out > 0
    assert ok.sum() > 0.5 * ok.size
    # (bilinear between pixel centres; the outer half pixel repeats the border)
    mid = ok & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    assert mid.sum() > 0.95 * ok.sum()
    np.testing.assert_allclose(rgb_d[mid, 0] * W, u[mid], atol=2e-3)
    np.testing.assert_allclose(rgb_d[mid, 1] * H, v[mid], atol=2e-3)
    np.testing.assert_array_equal(depth_out[ok], depth_d.astype(np.float32)[ok])
    assert np.all(rgb_d[~ok] == 0)
    # wall pixels hidden from the colour camera by the rectangle are dropped
    truth_c, rect_c = _raycast(COLOR_CAM, T)
    ui = np.clip(np.rint(u), 0, W - 1).astype(int)
    vi = np.clip(np.rint(v), 0, H - 1).astype(int)
    zc = (pts @ T[:3, :3].T + T[:3, 3])[..., 2]
    hidden = (rect_d == 0) & (rect_c[vi, ui] == 1) & (zc > truth_c[vi, ui] + 0.05)
    hidden = cv2.erode(hidden.astype(np.uint8), np.ones((3, 3))).astype(bool)
    assert hidden.sum() > 10
    assert not ok[hidden].any()


def test_bad_shapes_name_the_problem():
    from sgtool.errors import DataError

    with pytest.raises(DataError, match="depth camera is 160x120"):
        register_depth(np.zeros((10, 10), np.float32), DEPTH_CAM, COLOR_CAM, np.eye(4))
    with pytest.raises(DataError, match="4, 5 or 8"):
        register_depth(
            np.zeros((120, 160), np.float32),
            DEPTH_CAM,
            Camera(20, 10, 5, 5, 10, 5, (0.1, 0.2, 0.3)),
            np.eye(4),
        )
