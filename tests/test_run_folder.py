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


def test_typed_checkpoint_round_trip_and_old_extra():
    from sgtool.run_folder import RESUME_KEYS, Checkpoint, SlamRecord

    c2w = _poses(3)
    gt = [c2w[0], None, c2w[2]]
    extra = {
        "holdout": [2], "frame_stats": [{"index": 0}, {"index": 1, "skipped": True}, {"index": 2}],
        "track_losses": [0.5], "gt_c2w": gt, "scene_radius": 1.5, "ba_seconds": 0.25,
        "elapsed_s": 3.0, "timing_s": {"io": 0.5}, "initialised": True, "backend": "native",
        "semantics": "gt",
        "prototypes": torch.eye(3), "rng": {"seed": 4}, "keyframe_c2w": [torch.eye(4)],
        "ba_frames": [1], "loop": {"graph": {"ids": [0]}},
    }  # fmt: skip
    d = {
        "version": "0.1.0", "map": {"means": torch.zeros(1, 3)}, "c2w": c2w,
        "timestamps": [0.0, 0.5, 1.0], "keyframes": [0], "classifier": None,
        "class_names": None, "class_colors": None, "camera": {"width": 4}, "next_frame": 3,
        "config": {"seed": 4}, "sequence": {"path": "x"}, "extra": extra,
    }  # fmt: skip
    ck = Checkpoint.from_dict(d, require=RESUME_KEYS)
    assert ck.extra.holdout == [2] and ck.extra.skipped_frames() == {1}
    assert ck.extra.scene_radius == 1.5 and ck.extra.ba_frames == [1]
    back = ck.to_dict()
    assert list(back) == list(d) and list(back["extra"]) == list(extra)  # the saved layout
    np.testing.assert_array_equal(back["c2w"], c2w)
    assert back["extra"]["gt_c2w"][1] is None
    np.testing.assert_array_equal(back["extra"]["gt_c2w"][2], c2w[2])
    # a checkpoint from before keyframe_c2w / ba_frames existed still loads (defaults) ...
    old = {k: v for k, v in extra.items() if k not in ("keyframe_c2w", "ba_frames", "loop")}
    rec = SlamRecord.from_dict(old, require=RESUME_KEYS)
    assert rec.keyframe_c2w is None and rec.ba_frames == [] and rec.holdout == [2]
    assert rec.loop is None and ck.extra.loop == {"graph": {"ids": [0]}}
    # ... but one without the loop's state cannot be resumed
    with pytest.raises(KeyError, match="track_losses"):
        SlamRecord.from_dict({k: v for k, v in old.items() if k != "track_losses"}, RESUME_KEYS)
    assert SlamRecord.from_dict({}).skipped_frames() == set()  # enough to evaluate a run
