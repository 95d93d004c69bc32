"""`sgtool eval` on real `sgtool slam` runs: held-out frames, agreement with the SLAM's own
metrics.json, and ATE against evo reading the run's TUM files (a real TUM fr1/xyz run)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from sgtool.cli import app

FAST = ["--set", "tracking.iterations=10", "--set", "mapping.iterations=4",
        "--set", "mapping.first_iterations=10"]  # fmt: skip


def _slam(*args: str) -> None:
    res = CliRunner().invoke(app, ["--device", "cpu", "slam", *args])
    assert res.exit_code == 0, res.output


@pytest.fixture(scope="module")
def synth_run(tmp_path_factory):
    """A 7-frame semantic SLAM run with every 3rd frame held out, scene with 2 novel views."""
    from sgtool.synth import SynthConfig, write_scene

    root = tmp_path_factory.mktemp("slam_eval")
    scene = root / "scene"
    write_scene(scene, SynthConfig(frames=7, width=160, height=120, seed=1, novel=2))
    run = root / "run"
    _slam(str(scene), "--out", str(run), "--recipe", "synthetic", "--set", "data.downscale=0.5",
          "--set", "eval.holdout_every=3", "--set", "eval.every=5", *FAST)  # fmt: skip
    return run


@pytest.mark.slow
def test_held_out_frames_are_not_mapped_and_are_evaluated(synth_run):
    from sgtool.eval.protocol import evaluate_run
    from sgtool.run_folder import load_run

    run = load_run(synth_run)
    holdout = run.extra["holdout"]
    assert holdout == [3, 6]
    assert not set(run.keyframes) & set(holdout)
    stats = {s["index"]: s for s in run.extra["frame_stats"]}
    for i in holdout:
        assert stats[i]["held_out"] and not stats[i]["mapped"] and not stats[i]["keyframe"]
    res = evaluate_run(synth_run, every=1, novel=True, num_samples=0)
    m = res.metrics
    assert m["holdout_eval_frames"] == holdout
    assert not set(m["eval_frames"]) & set(holdout)
    assert m["novel_eval_frames"] == [0, 1]
    assert m["holdout_psnr_db"] > 10 and 0 < m["holdout_miou"] <= 100


@pytest.mark.slow
def test_eval_reproduces_the_slam_metrics(synth_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(synth_run, run)
    before = json.loads((run / "metrics.json").read_text())
    # eval.every=5 and holdout 3, 6: both evaluate frames 0 and 5 (held-out frames are never
    # "tracked" frames in `sgtool eval`; the SLAM's own summary does not exclude them)
    res = CliRunner().invoke(app, ["eval", str(run), "--every", "5", "--no-report"])
    assert res.exit_code == 0, res.output
    after = json.loads((run / "metrics.json").read_text())
    assert after["eval_frames"] == before["eval_frames"] == [0, 5]
    for key in ("ate_rmse_cm", "ate_mean_cm", "psnr_db", "ssim", "depth_l1_cm", "miou"):
        assert after[key] == pytest.approx(before[key], abs=1e-3), key
    assert set(before) <= set(after)  # no key of the SLAM's metrics.json is lost


@pytest.mark.slow
def test_ate_equals_evo_on_a_real_tum_run(tum_fr1_xyz, tmp_path):
    from evo.core import metrics, sync
    from evo.tools import file_interface

    from sgtool.eval.protocol import evaluate_run

    run = tmp_path / "tum_run"
    _slam(str(tum_fr1_xyz), "--out", str(run), "--recipe", "tum", "--max-frames", "6", *FAST)
    ref = file_interface.read_tum_trajectory_file(str(run / "trajectory_gt.txt"))
    est = file_interface.read_tum_trajectory_file(str(run / "trajectory.txt"))
    ref, est = sync.associate_trajectories(ref, est, max_diff=1e-4)
    est.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    m = evaluate_run(run, every=5, num_samples=0).metrics
    assert m["ate_frames"] == 6
    assert m["ate_rmse_cm"] / 100 == pytest.approx(
        ape.get_statistic(metrics.StatisticsType.rmse), abs=1e-6
    )
    assert m["ate_max_cm"] / 100 == pytest.approx(
        ape.get_statistic(metrics.StatisticsType.max), abs=1e-6
    )
    assert "miou" not in m  # a run without semantics reports none
    assert np.isfinite(m["psnr_db"]) and m["depth_l1_cm"] > 0
