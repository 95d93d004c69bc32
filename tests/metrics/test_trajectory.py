"""Trajectory metrics against evo (an independent implementation) on real TUM poses."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sgtool.metrics.trajectory import align_rigid, align_trajectory, ate, ate_errors, rpe
from sgtool.run_folder import read_tum_trajectory


def _perturbed(gt: np.ndarray, seed: int = 0) -> np.ndarray:
    """gt moved into another world frame, with drift and noise (a plausible SLAM estimate)."""
    rng = np.random.default_rng(seed)
    world = np.eye(4)
    world[:3, :3] = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    world[:3, 3] = [2.0, -0.5, 1.0]
    est = np.empty_like(gt)
    for i, p in enumerate(gt):
        noise = np.eye(4)
        noise[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix()
        noise[:3, 3] = rng.normal(0, 0.01, 3) + 0.0002 * i  # 1 cm noise plus drift
        est[i] = world @ p @ noise
    return est


@pytest.fixture
def tum_gt(tum_fr1_xyz) -> np.ndarray:
    _, c2w = read_tum_trajectory(tum_fr1_xyz / "groundtruth.txt")
    return c2w[::10][:250]  # 250 poses spread over the whole recording


def _evo(est: np.ndarray, gt: np.ndarray):
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    stamps = np.arange(len(gt), dtype=float)
    ref = PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps)
    tra = PoseTrajectory3D(poses_se3=list(est), timestamps=stamps)
    aligned = copy.deepcopy(tra)
    aligned.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, aligned))
    return ape.get_all_statistics(), ref, tra


def test_ate_matches_evo_ape(tum_gt):
    est = _perturbed(tum_gt)
    stats, _, _ = _evo(est, tum_gt)
    ours = ate(est, tum_gt)
    for key in ("rmse", "mean", "median", "max", "min", "std"):
        assert abs(ours[f"{key}_cm"] / 100.0 - stats[key]) < 1e-6, key
    assert ours["frames"] == len(tum_gt)
    assert 0.5 < ours["rmse_cm"] < 10.0  # the perturbation is a few cm, not zero


def test_rpe_matches_evo(tum_gt):
    from evo.core import metrics

    est = _perturbed(tum_gt, seed=3)
    _, ref, tra = _evo(est, tum_gt)
    ours = rpe(est, tum_gt, delta=1)
    for rel, key, scale in (
        (metrics.PoseRelation.translation_part, "trans", 100.0),
        (metrics.PoseRelation.rotation_angle_deg, "rot", 1.0),
    ):
        m = metrics.RPE(rel, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
        m.process_data((ref, tra))
        s = m.get_all_statistics()
        unit = "cm" if key == "trans" else "deg"
        assert ours[f"{key}_rmse_{unit}"] == pytest.approx(s["rmse"] * scale, abs=1e-6)
        assert ours[f"{key}_mean_{unit}"] == pytest.approx(s["mean"] * scale, abs=1e-6)
        assert ours[f"{key}_max_{unit}"] == pytest.approx(s["max"] * scale, abs=1e-6)
    assert ours["pairs"] == len(tum_gt) - 1


def test_align_recovers_known_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3))
    rot = Rotation.from_rotvec([0.4, 0.2, -0.9]).as_matrix()
    t = np.array([0.5, -2.0, 3.0])
    dst = 1.7 * src @ rot.T + t
    r2, t2, s2 = align_rigid(src, dst, with_scale=True)
    np.testing.assert_allclose(r2, rot, atol=1e-10)
    np.testing.assert_allclose(t2, t, atol=1e-10)
    assert s2 == pytest.approx(1.7, abs=1e-10)
    # without scale: still a proper rotation (det +1), translation fits the centroid
    r3, t3, s3 = align_rigid(src, dst)
    assert s3 == 1.0 and np.linalg.det(r3) == pytest.approx(1.0)
    np.testing.assert_allclose(r3 @ src.mean(0) + t3, dst.mean(0), atol=1e-10)


def test_align_handles_reflection_case():
    """Planar / reflected correspondences must still give det(R) = +1 (Umeyama's sign fix)."""
    src = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    dst = src * np.array([1, -1, 1])  # a mirror image: best proper rotation is not identity
    r, _, _ = align_rigid(src, dst)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_ate_zero_for_rigidly_moved_copy(tum_gt):
    world = np.eye(4)
    world[:3, :3] = Rotation.from_rotvec([0.0, 2.0, 0.5]).as_matrix()
    world[:3, 3] = [10.0, 0.0, -3.0]
    est = world @ tum_gt
    assert ate(est, tum_gt)["rmse_cm"] < 1e-8
    assert ate(est, tum_gt, align=False)["rmse_cm"] > 100.0
    aligned, S = align_trajectory(est, tum_gt)
    np.testing.assert_allclose(aligned, tum_gt, atol=1e-9)
    np.testing.assert_allclose(S @ world, np.eye(4), atol=1e-9)
    assert rpe(est, tum_gt)["trans_rmse_cm"] < 1e-8


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\[T, 4, 4\]"):
        ate(np.zeros((5, 3, 4)), np.zeros((5, 3, 4)))
    with pytest.raises(ValueError, match="differ in length"):
        ate_errors(np.tile(np.eye(4), (5, 1, 1)), np.tile(np.eye(4), (4, 1, 1)))
    with pytest.raises(ValueError, match="delta"):
        rpe(np.tile(np.eye(4), (5, 1, 1)), np.tile(np.eye(4), (5, 1, 1)), delta=5)
