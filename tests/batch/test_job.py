"""One sequence's batch job without Ray: a real interruption is resumed, finished work skipped,
eval added later, a corrupt sequence fails alone with a one-line error."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sgtool.batch.job import pending_steps, run_job
from sgtool.batch.plan import make_specs

from .conftest import CHEAP, FRAMES


@pytest.mark.slow
def test_interrupted_run_is_resumed_then_skipped_then_evaluated(tiny_seqs, tmp_path, monkeypatch):
    from sgtool.slam.pipeline import SlamPipeline

    (spec,) = make_specs([tiny_seqs["a"]], tmp_path / "out", overrides=CHEAP, cpus=1)
    run = Path(spec.run_dir)
    step = SlamPipeline.step

    def interrupted_step(self, frame):  # Ctrl-C while frame 2 is processed
        if frame.index == 2:
            raise KeyboardInterrupt
        return step(self, frame)

    monkeypatch.setattr(SlamPipeline, "step", interrupted_step)
    from sgtool.errors import Interrupted

    with pytest.raises(Interrupted):  # slam turns Ctrl-C into its one resume line
        run_job(spec)
    monkeypatch.setattr(SlamPipeline, "step", step)
    assert (run / "checkpoint.pt").is_file() and not (run / "metrics.json").exists()
    assert pending_steps(spec) == ["slam"]

    phases = []
    res = run_job(spec, report=lambda name, phase: phases.append((name, phase)))
    assert res.status == "done" and res.steps == ["slam (resumed)"], res
    assert phases == [("room", "slam"), ("room", "")]
    m = json.loads((run / "metrics.json").read_text())
    assert m["frames"] == FRAMES == res.metrics["frames"]
    assert len((run / "trajectory.txt").read_text().splitlines()) == FRAMES
    assert m["ate_rmse_cm"] < 20.0  # 4 frames at 32x24 with a cheap recipe: coarse, not lost
    log = Path(spec.log_path).read_text()
    assert "1 torch threads" in log and "--- done" in log
    assert "recipe: synthetic (chosen for a 64x48 sgtool synth scene" in log  # issue 31
    assert "recipe: the run's own config.toml (resumed)" in log

    stamp = (run / "checkpoint.pt").stat().st_mtime_ns
    assert pending_steps(spec) == []
    res = run_job(spec)
    assert res.status == "skipped" and res.steps == [] and res.metrics["frames"] == FRAMES
    assert (run / "checkpoint.pt").stat().st_mtime_ns == stamp

    (spec,) = make_specs([tiny_seqs["a"]], tmp_path / "out", overrides=CHEAP, evaluate=True,
                         exports=("ply",))  # fmt: skip
    assert pending_steps(spec) == ["eval", "ply"]
    res = run_job(spec)
    assert res.status == "done" and res.steps == ["eval", "ply"], res
    m = json.loads((run / "metrics.json").read_text())
    assert m["eval"]["every"] == 5 and m["frames"] == FRAMES and "psnr_db" in m
    assert (run / "export" / "gaussians.ply").stat().st_size > 1000
    assert (run / "checkpoint.pt").stat().st_mtime_ns == stamp
    assert pending_steps(spec) == []


@pytest.mark.slow
def test_corrupt_sequence_fails_alone_with_one_line(tiny_seqs, tmp_path):
    (spec,) = make_specs([tiny_seqs["broken"]], tmp_path / "out", overrides=CHEAP)
    res = run_job(spec)
    assert res.status == "failed" and res.steps == []
    assert res.error.startswith("slam: cannot read depth image ")
    assert "depth000002.png; the file is truncated (re-copy it)" in res.error  # cut at 100 B
    assert res.error.endswith("--resume)")  # slam's hint: the frames done are checkpointed
    assert "\n" not in res.error
    log = Path(spec.log_path).read_text()
    assert "Traceback" in log and "DataError" in log
    assert pending_steps(spec) == ["slam"]  # not finished: a re-run tries again
