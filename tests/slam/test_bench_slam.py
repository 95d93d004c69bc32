"""`sgtool bench slam`: sgtool and the Open3D odometry peer on the same frames, one row each."""

from __future__ import annotations

import json
import sys

import pytest
from typer.testing import CliRunner

from sgtool.cli import app

KEYS = {"system", "sequence", "frames", "seconds", "seconds_per_frame", "ate_rmse_cm"}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from sgtool.synth import SynthConfig, write_scene

    return write_scene(
        tmp_path_factory.mktemp("bench") / "S", SynthConfig(frames=4, width=160, height=120)
    )


@pytest.mark.slow
def test_bench_slam_runs_sgtool_and_the_peer_on_the_same_frames(scene):
    args = ["bench", "slam", str(scene), "--peer", "open3d", "--max-frames", "4", "--json",
            "--set", "mapping.first_iterations=10", "--set", "mapping.iterations=3",
            "--set", "tracking.iterations=8"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    # one JSON object per line on stdout; the recipe line goes to stderr (mixed in here)
    lines = result.output.strip().splitlines()
    assert "recipe: synthetic (chosen for a 160x120 sgtool synth scene" in result.output
    rows = [json.loads(line) for line in lines if line.startswith("{")]
    assert [r["system"] for r in rows] == ["sgtool", "open3d"]
    ours, peer = rows
    for r in rows:
        assert set(r) >= KEYS and r["frames"] == 4 and r["sequence"] == "S"
        assert r["seconds"] > 0
        # seconds is rounded to 1 ms and seconds_per_frame to 0.1 ms, each from the raw time
        assert abs(r["seconds_per_frame"] - r["seconds"] / 4) <= 0.0005 / 4 + 0.00005 + 1e-9
        assert 0 <= r["ate_rmse_cm"] <= r["ate_max_cm"]
    assert ours["resolution"] == [80, 60] and peer["resolution"] == [160, 120]
    assert peer["ate_rmse_cm"] < 0.5  # exact depth: frame-to-frame odometry within mm
    assert ours["ate_ratio_vs_open3d"] == pytest.approx(
        ours["ate_rmse_cm"] / peer["ate_rmse_cm"], rel=2e-3
    )
    assert ours["time_ratio_vs_open3d"] == pytest.approx(
        ours["seconds_per_frame"] / peer["seconds_per_frame"], rel=5e-3
    )


def test_bench_slam_rejects_an_unknown_peer_in_one_line(scene, capsys, monkeypatch):
    from sgtool.cli import main

    monkeypatch.setattr(sys, "argv", ["sgtool", "bench", "slam", str(scene), "--peer", "orb"])
    with pytest.raises(SystemExit) as exc:
        main()
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert exc.value.code == 2 and len(lines) == 1, err
    assert lines[0].startswith("error: --peer 'orb' is not known") and "Traceback" not in err
