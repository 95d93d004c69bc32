"""Loop verification: ORB + RANSAC + ICP (sgtool.slam.loop.verify)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

if "loop_scene" not in sys.modules:
    _spec = importlib.util.spec_from_file_location(
        "loop_scene", Path(__file__).with_name("loop_scene.py")
    )
    _mod = importlib.util.module_from_spec(_spec)
    sys.modules["loop_scene"] = _mod
    _spec.loader.exec_module(_mod)
loop_scene = sys.modules["loop_scene"]


from sgtool.slam.loop.verify import kabsch, register  # noqa: E402


def _rel_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    d = np.linalg.inv(T_true) @ T_est
    angle = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(d[:3, 3])), float(angle)


def _view(c2w: np.ndarray, kf_id: int):
    db = loop_scene.keyframe_database()
    rgb, depth = loop_scene.render(c2w)
    return db.describe(kf_id, rgb, depth, None), db


def test_kabsch_recovers_a_rigid_motion():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(30, 3))
    T = loop_scene.moved(np.eye(4), (0.3, -0.1, 0.2), 25.0)
    q = p @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(kabsch(p, q), T, atol=1e-10)


def test_register_recovers_a_known_relative_pose_without_a_prior():
    _, _, poses = loop_scene.scene()
    for kf, (t, yaw) in ((60, ((0.10, 0.0, -0.05), 8.0)), (120, ((-0.06, 0.03, 0.08), -10.0))):
        src_c2w = loop_scene.moved(poses[kf], t, yaw)
        source, db = _view(src_c2w, 900)
        target = db[kf]
        reg = register(source, target)  # init=None: the pose is unknown (relocalisation)
        assert reg.accepted, reg.reason
        assert reg.reason == "accepted" and reg.source == 900 and reg.target == kf
        true = np.linalg.inv(target.c2w) @ src_c2w
        dm, ddeg = _rel_error(reg.T_target_source, true)
        assert dm < 0.01 and ddeg < 1.0, (dm, ddeg)
        assert reg.feature_inliers >= 20 and reg.fitness >= 0.5 and reg.inlier_rmse_m < 0.01
        assert reg.information.shape == (6, 6)
        assert np.allclose(reg.information, reg.information.T)
        assert np.linalg.eigvalsh(reg.information).min() > 0


def test_register_rejects_a_pair_that_does_not_overlap_with_a_reason():
    _, _, poses = loop_scene.scene()
    source, db = _view(loop_scene.moved(poses[40], (0, 0, 0), 180.0), 901)  # looking back
    reg = register(source, db[40])
    assert not reg.accepted
    assert reg.reason != "accepted" and any(ch.isdigit() for ch in reg.reason), reg.reason
    # two keyframes half a lap apart do not overlap either
    reg = register(db[0], db[100])
    assert not reg.accepted and reg.reason != "accepted"


def test_register_is_deterministic():
    db = loop_scene.keyframe_database()
    a = register(db[50], db[60], seed=3)
    b = register(db[50], db[60], seed=3)
    assert a.accepted and b.accepted
    assert np.array_equal(a.T_target_source, b.T_target_source)
    assert np.array_equal(a.information, b.information)
    assert (a.fitness, a.inlier_rmse_m, a.feature_inliers) == (
        b.fitness,
        b.inlier_rmse_m,
        b.feature_inliers,
    )


def test_information_matrix_matches_open3d():
    import open3d as o3d

    from sgtool.slam.loop.verify import information_matrix

    db = loop_scene.keyframe_database()
    reg = register(db[50], db[60])
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(db[50].points.astype(np.float64)))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(db[60].points.astype(np.float64)))
    ref = o3d.pipelines.registration.get_information_matrix_from_point_clouds(
        src, tgt, 0.05, reg.T_target_source
    )
    ours = information_matrix(db[50], db[60], reg.T_target_source, 0.05)
    assert ref[3, 3] > 100  # hundreds of correspondences
    np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-9)
