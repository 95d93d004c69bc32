"""The `tum` recipe on real Kinect data against Open3D's frame-to-frame odometry, the issue-13
target (ATE <= 0.9x the peer's in one `bench slam` call); skipped without the data."""

from __future__ import annotations

import pytest

from sgtool.config import load_config
from sgtool.data import open_sequence
from sgtool.slam.bench import bench_open3d, bench_sgtool

pytestmark = [pytest.mark.data, pytest.mark.slow]


def test_tum_recipe_is_under_0p9x_the_odometry_peer_on_tum_fr1_xyz(tum_fr1_xyz):
    seq = open_sequence(tum_fr1_xyz)
    ours = bench_sgtool(load_config("tum", ["device=cpu", "checkpoint.every=0"]), seq)
    peer = bench_open3d(load_config("tum"), seq)
    assert ours["frames"] == peer["frames"] == 37
    assert ours["track_failures"] == 0 and ours["resolution"] == [156, 116]
    # measured: 0.542 cm against 0.746 cm (0.726x)
    assert ours["ate_rmse_cm"] < 0.9 * peer["ate_rmse_cm"], (ours, peer)
    assert peer["ate_rmse_cm"] == pytest.approx(0.746, abs=0.005)
