"""`sgtool slam` on awkward ground: a finished run resumed, a corrupt frame, an --out that is not
a run, a full disk while resuming, Ctrl-C. Two tiny SLAM runs (4 frames at 32x24)."""

from __future__ import annotations

import errno
import json
import shutil
import sys

import pytest

from sgtool.cli import main


def _lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from sgtool.synth import SynthConfig, write_scene

    path = tmp_path_factory.mktemp("robust") / "s"
    write_scene(path, SynthConfig(frames=4, width=64, height=48, seed=7))
    return path


@pytest.fixture(scope="module")
def finished_run(scene, tmp_path_factory):
    """A finished 4-frame run; tests copy it before changing anything."""
    run = tmp_path_factory.mktemp("robust_run") / "run"
    mp = pytest.MonkeyPatch()
    mp.setattr(sys, "argv", ["sgtool", "slam", str(scene), "--out", str(run), "--json"])
    try:
        with pytest.raises(SystemExit) as exc:
            main()
        assert exc.value.code in (0, None)
    finally:
        mp.undo()
    return run


def _copy(run, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(run, dst)
    return dst


def test_resume_of_a_finished_run_rewrites_nothing(sgtool_cli, scene, finished_run, tmp_path):
    run = _copy(finished_run, tmp_path)
    # one drawing, one name: plots/trajectory.png is report/trajectory.png's drawing, and the
    # slam-only curves have their own name (report/per_frame.png is eval's)
    names = sorted(p.name for p in (run / "plots").iterdir())
    assert names == ["render_metrics.png", "tracking.png", "trajectory.png"]
    m = json.loads((run / "metrics.json").read_text())
    m["lpips"] = 0.125  # as `sgtool eval` adds
    (run / "metrics.json").write_text(json.dumps(m))
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    code, out, err = sgtool_cli("slam", scene, "--out", run, "--resume")
    assert code == 0, err
    assert "already finished (4 frames); nothing was rewritten" in err
    assert "--force" in err
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before
    assert "ATE RMSE" in out  # the stored summary is still shown
    code, _, err = sgtool_cli("slam", scene, "--out", run, "--resume", "--force")
    assert code == 0, err
    redone = json.loads((run / "metrics.json").read_text())
    assert "lpips" not in redone and redone["frames"] == 4
    assert redone["ate_rmse_cm"] == m["ate_rmse_cm"]  # same state, same numbers


def test_force_without_resume_is_a_one_line_error(sgtool_cli, scene, tmp_path):
    code, _, err = sgtool_cli("slam", scene, "--out", tmp_path / "r", "--force")
    assert code == 2 and _lines(err) == [err.strip()] and "--force only goes with --resume" in err


def test_out_that_is_not_a_run_is_refused(sgtool_cli, scene, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep\n")
    code, _, err = sgtool_cli("slam", scene, "--out", mine)
    assert code == 2 and len(_lines(err)) == 1
    assert "not empty and not a run folder (it holds notes.txt)" in err
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    code, _, err = sgtool_cli("slam", scene, "--out", mine / "notes.txt")
    assert code == 2 and "is a file, not a folder" in err
    assert (mine / "notes.txt").read_text() == "keep\n"


def test_disk_full_while_resuming_keeps_the_checkpoint(
    sgtool_cli, monkeypatch, scene, finished_run, tmp_path
):
    from sgtool import files

    run = _copy(finished_run, tmp_path)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(files.os, "fsync", full)
    code, _, err = sgtool_cli("slam", scene, "--out", run, "--resume", "--force")
    assert code == 2 and len(_lines(err)) == 1, err
    assert err.startswith(f"error: {run}") and "No space left on device" in err
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before


def test_corrupt_frame_keeps_the_checkpoint_and_says_how_to_resume(
    sgtool_cli, scene, finished_run, tmp_path
):
    seq = tmp_path / "s"
    shutil.copytree(scene, seq)
    depth = seq / "results" / "depth000002.png"
    good = depth.read_bytes()
    depth.write_bytes(good[: len(good) // 3])  # a truncated PNG
    run = tmp_path / "run"
    code, _, err = sgtool_cli("slam", seq, "--out", run)
    # the run's start line (issue 31: the recipe it uses), then the one error line
    lines = _lines(err)
    assert code == 2 and len(lines) == 2 and lines[0].startswith("recipe: synthetic ("), err
    assert lines[1].startswith("error: ")
    assert "depth000002.png" in err and "keeps frames 0-1" in err
    assert f"sgtool slam {seq} --out {run} --resume" in err
    depth.write_bytes(good)
    code, _, err = sgtool_cli("slam", seq, "--out", run, "--resume")
    assert code == 0, err
    m = json.loads((run / "metrics.json").read_text())
    ref = json.loads((finished_run / "metrics.json").read_text())
    assert m["frames"] == 4
    assert m["ate_rmse_cm"] == pytest.approx(ref["ate_rmse_cm"], abs=1e-9)


def test_ctrl_c_prints_one_resume_line_and_exits_130(sgtool_cli, monkeypatch, scene, tmp_path):
    from sgtool.slam.pipeline import SlamPipeline

    real = SlamPipeline.step

    def step(self, frame):
        if self.next_frame == 1:
            raise KeyboardInterrupt
        return real(self, frame)

    monkeypatch.setattr(SlamPipeline, "step", step)
    run = tmp_path / "run"
    code, _, err = sgtool_cli("slam", scene, "--out", run)
    assert code == 130
    lines = _lines(err)
    assert lines[0].startswith("recipe: synthetic (")  # the run's start line (issue 31)
    assert lines[1:] == [
        f"interrupted after 1 frame; checkpoint saved. Continue with: "
        f"sgtool slam {scene} --out {run} --resume"
    ]
    assert (run / "checkpoint.pt").is_file()
