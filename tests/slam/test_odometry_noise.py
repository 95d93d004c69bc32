"""tracking.odometry_noise_m / _deg: seeded drift for loop-closure tests (off by default)."""

from __future__ import annotations

import numpy as np
import pytest

from sgtool.config import load_config
from sgtool.errors import ConfigError
from sgtool.slam.odometry_noise import odometry_noise


def _rotvec(r: np.ndarray) -> np.ndarray:
    """Rotation vector (radians) of a [3, 3] rotation."""
    theta = np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return axis / (2 * np.sin(theta)) * theta if theta > 1e-12 else np.zeros(3)


def test_noise_is_off_by_default_and_seeded_per_frame():
    cfg = load_config(None)
    assert cfg.tracking.odometry_noise_m == 0 and cfg.tracking.odometry_noise_deg == 0
    assert odometry_noise(0, 5, 0.0, 0.0) is None
    a = odometry_noise(3, 7, 0.001, 0.1)
    np.testing.assert_array_equal(a, odometry_noise(3, 7, 0.001, 0.1))
    assert not np.allclose(a, odometry_noise(3, 8, 0.001, 0.1))
    assert not np.allclose(a, odometry_noise(4, 7, 0.001, 0.1))
    np.testing.assert_allclose(a[:3, :3].T @ a[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(a[:3, :3]) == pytest.approx(1.0) and a[3].tolist() == [0, 0, 0, 1]
    with pytest.raises(ConfigError, match="tracking.odometry_noise_deg must be >= 0"):
        load_config(None, ["tracking.odometry_noise_deg=-1"])


def test_noise_is_a_bias_along_the_camera_y_axis_plus_unit_jitter():
    p = [odometry_noise(0, i, 0.002, 0.05) for i in range(4000)]
    t = np.array([q[:3, 3] for q in p]) / 0.002
    w = np.array([_rotvec(q[:3, :3]) for q in p]) / np.deg2rad(0.05)
    # mean = the bias (0, 1, 0) x the amplitude; per-component std 1 x the amplitude
    np.testing.assert_allclose(t.mean(0), [0, 1, 0], atol=0.06)
    np.testing.assert_allclose(w.mean(0), [0, 1, 0], atol=0.06)
    np.testing.assert_allclose(t.std(0), 1.0, atol=0.05)
    np.testing.assert_allclose(w.std(0), 1.0, atol=0.05)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from sgtool.synth import SynthConfig, write_scene

    out = tmp_path_factory.mktemp("drift") / "scene"
    return write_scene(out, SynthConfig(frames=16, width=160, height=120, seed=1))


def _run(scene, out, extra=()):
    from sgtool.run_folder import read_tum_trajectory
    from sgtool.slam.run import run_slam

    # every frame is the odometry reference: the noise of each frame stays in the chain
    cfg = load_config("synthetic", ["device=cpu", "checkpoint.every=0", "ba.enabled=false",
                                    "tracking.odometry_reference_every=1", *extra])  # fmt: skip
    run_slam(scene, out, cfg)
    return read_tum_trajectory(out / "trajectory.txt")[1]


@pytest.mark.slow
def test_noisy_odometry_drifts_by_the_injected_perturbations(scene, tmp_path):
    noise = ["tracking.odometry_noise_m=0.001", "tracking.odometry_noise_deg=0.1"]
    base = _run(scene, tmp_path / "base")
    zero = _run(scene, tmp_path / "zero", ["tracking.odometry_noise_m=0",
                                           "tracking.odometry_noise_deg=0"])  # fmt: skip
    np.testing.assert_array_equal(zero, base)  # 0 = off, bit for bit
    noisy = _run(scene, tmp_path / "noisy", noise)
    np.testing.assert_array_equal(_run(scene, tmp_path / "again", noise), noisy)  # seeded
    # each frame's odometry measures the same motion, then its perturbation P_i is appended:
    # noisy step i = noise-free step i @ P_i (odometry started from a slightly different
    # guess may land elsewhere now and then: measured 1 of 15 steps, 2.6 cm off)
    same = 0
    for i in range(1, len(base)):
        step = np.linalg.inv(base[i - 1]) @ base[i] @ odometry_noise(0, i, 0.001, 0.1)
        got = np.linalg.inv(noisy[i - 1]) @ noisy[i]
        same += bool(np.abs(got[:3, 3] - step[:3, 3]).max() < 5e-4)
    assert same >= 12
    drift = np.linalg.norm(noisy[:, :3, 3] - base[:, :3, 3], axis=1)
    assert drift[-1] > 0.01 and drift[-1] > 3 * drift[4]  # grows along the run (measured
    # 0.58 cm at frame 4, 3.3 cm at 15)
    rel = np.einsum("ji,jk->ik", noisy[-1, :3, :3], base[-1, :3, :3])
    turned = np.degrees(np.arccos((np.trace(rel) - 1) / 2))
    assert 0.7 < turned < 3.0  # 15 biased steps of 0.1 degrees + jitter (measured 2.0)
