"""The loaders on the real data in $SGTOOL_DATA (default ../shared/data; skipped when absent)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from sgtool.data import open_sequence

pytestmark = pytest.mark.data


def _backproject(frame, camera) -> np.ndarray:
    """[N, 3] world points of the valid depth pixels of ``frame``."""
    v, u = np.nonzero(frame.depth_m > 0)
    z = frame.depth_m[v, u].astype(np.float64)
    pc = np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], 1)
    return pc @ frame.c2w[:3, :3].T + frame.c2w[:3, 3]


def _mesh_distance(mesh_path, points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def test_tum_37_frames_and_nearest_groundtruth(tum_fr1_xyz):
    seq = open_sequence(tum_fr1_xyz)
    assert seq.format_name == "tum" and len(seq) == 37
    assert seq.preset == "freiburg1" and seq.camera.distortion is None
    f0 = seq[0]
    t_rgb = float((tum_fr1_xyz / "rgb.txt").read_text().split("\n")[3].split()[0])
    assert f0.timestamp == pytest.approx(t_rgb)
    gt = np.loadtxt(tum_fr1_xyz / "groundtruth.txt", comments="#")
    row = gt[np.argmin(np.abs(gt[:, 0] - t_rgb))]
    assert abs(row[0] - t_rgb) < 0.005
    qx, qy, qz, qw = row[4:8]
    rot = quaternion_to_matrix_wxyz(torch.tensor([qw, qx, qy, qz], dtype=torch.float64)).numpy()
    np.testing.assert_allclose(f0.c2w[:3, 3], row[1:4], atol=1e-12)
    np.testing.assert_allclose(f0.c2w[:3, :3], rot, atol=1e-9)
    assert all(seq[i].c2w is not None for i in (1, 36))


def quaternion_to_matrix_wxyz(q):
    from sgtool.geometry.se3 import quaternion_to_matrix

    return quaternion_to_matrix(q)


def test_tum_undistortion_matches_opencv_and_invents_no_depth(tum_fr1_xyz):
    seq = open_sequence(tum_fr1_xyz)
    f0 = seq[0]
    e = seq.entries[0]
    raw_depth = cv2.imread(str(e.depth), cv2.IMREAD_UNCHANGED)
    loaded = np.round(f0.depth_m[f0.depth_m > 0] * 5000).astype(np.int64)
    assert np.isin(loaded, np.unique(raw_depth)).all()  # nearest sampling: only raw values
    assert not np.array_equal(f0.depth_m, raw_depth / 5000.0)  # and it did undistort
    raw = seq.raw_camera
    ref = cv2.undistort(cv2.imread(str(e.rgb)), raw.K, np.array(raw.distortion))
    ref = cv2.cvtColor(ref, cv2.COLOR_BGR2RGB) / 255.0
    inner = (slice(40, -40), slice(40, -40))
    assert np.abs(f0.rgb[inner] - ref[inner]).mean() < 2 / 255


def test_tum_camera_override(tum_fr1_xyz):
    seq = open_sequence(tum_fr1_xyz, camera="freiburg3")
    assert (seq.camera.fx, seq.camera.fy) == (535.4, 539.2)
    f0 = seq[0]
    raw = cv2.imread(str(seq.entries[0].depth), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(f0.depth_m, raw / 5000.0, rtol=1e-6)  # no distortion: untouched


def test_replica_office0_depth_lies_on_mesh(replica_office0):
    seq = open_sequence(replica_office0)
    assert seq.format_name == "replica" and len(seq) == 4
    assert (seq.camera.width, seq.camera.height, seq.camera.fx, seq.camera.cx) == (
        1200,
        680,
        600.0,
        599.5,
    )
    assert seq.mesh_path is not None and seq.mesh_path.name == "office0_mesh.ply"
    f0 = seq[0]
    pts = _backproject(f0, seq.camera)[::7]
    d = _mesh_distance(seq.mesh_path, pts)
    assert np.median(d) < 0.02, np.median(d)


def test_replica_office0_downscaled_cropped_still_on_mesh(replica_office0):
    seq = open_sequence(replica_office0, downscale=0.25, crop=8, start=2)
    assert len(seq) == 2 and seq[0].source_index == 2
    assert (seq.camera.width, seq.camera.height) == (300 - 16, 170 - 16)
    f = seq[0]
    assert f.depth_m.shape == (154, 284) and f.rgb.shape == (154, 284, 3)
    d = _mesh_distance(seq.mesh_path, _backproject(f, seq.camera))
    assert np.median(d) < 0.02, np.median(d)
