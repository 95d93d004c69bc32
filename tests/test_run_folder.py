"""Run-folder contract: atomic checkpoint, load_run, TUM trajectories."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sgtool.errors import RunFolderError
from sgtool.geometry.camera import Camera
from sgtool.map.gaussian_map import GaussianMap
from sgtool.run_folder import (
    load_run,
    newest_run,
    read_tum_trajectory,
    save_checkpoint,
    write_tum_trajectory,
)


def _poses(n: int) -> np.ndarray:
    from sgtool.geometry.se3 import pose_from_quaternion_translation

    g = torch.Generator().manual_seed(1)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    t = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return pose_from_quaternion_translation(q, t).numpy()


def test_tum_trajectory_round_trip(tmp_path):
    c2w = _poses(7)
    ts = [0.1 * i for i in range(7)]
    write_tum_trajectory(tmp_path / "t.txt", ts, c2w)
    ts2, c2w2 = read_tum_trajectory(tmp_path / "t.txt")
    np.testing.assert_allclose(ts2, ts, atol=1e-6)
    np.testing.assert_allclose(c2w2, c2w, atol=1e-8)
    # the TUM order is tx ty tz qx qy qz qw
    first = (tmp_path / "t.txt").read_text().splitlines()[0].split()
    assert len(first) == 8
    assert float(first[1]) == pytest.approx(c2w[0, 0, 3], abs=1e-8)


def test_tum_trajectory_rejects_bad_lines(tmp_path):
    p = tmp_path / "bad.txt"
    p.write_text("0 1 2 3 0 0 0\n")
    with pytest.raises(RunFolderError, match="bad.txt:1: expected 8 numbers"):
        read_tum_trajectory(p)
    p.write_text("0 1 2 nan 0 0 0 1\n")
    with pytest.raises(RunFolderError, match="non-finite"):
        read_tum_trajectory(p)


def test_checkpoint_save_load_and_errors(tmp_path):
    n = 5
    gmap = GaussianMap.from_points(
        torch.randn(n, 3), torch.full((n,), 0.01), torch.rand(n, 3), torch.randn(n, 16), 0.7
    )
    head = torch.nn.Linear(16, 3)
    c2w = _poses(2)
    state = {
        "version": "test",
        "map": gmap.state_dict(),
        "c2w": torch.from_numpy(c2w),
        "timestamps": [0.0, 1.0],
        "keyframes": [0],
        "classifier": head.state_dict(),
        "class_names": ["a", "b", "c"],
        "class_colors": [(1, 2, 3), (4, 5, 6), (7, 8, 9)],
        "camera": Camera(32, 24, 30.0, 30.0, 15.5, 11.5).to_dict(),
        "next_frame": 2,
        "config": {"seed": 0},
        "sequence": {"path": "x", "format": "replica"},
        "extra": {},
    }
    run_dir = tmp_path / "run"
    save_checkpoint(run_dir, state)
    assert [p.name for p in run_dir.iterdir()] == ["checkpoint.pt"]  # no temp file left
    run = load_run(run_dir)
    assert len(run.map) == n
    torch.testing.assert_close(run.map.opacity, torch.full((n,), 0.7))
    np.testing.assert_allclose(run.c2w, c2w)
    expected = head(gmap.embeddings).argmax(-1).numpy()
    np.testing.assert_array_equal(run.labels_of_gaussians(), expected)
    assert newest_run(tmp_path) == run_dir
    with pytest.raises(RunFolderError, match="missing; run `sgtool slam"):
        load_run(tmp_path)
    (run_dir / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(RunFolderError, match="unreadable checkpoint"):
        load_run(run_dir)
