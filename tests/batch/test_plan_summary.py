"""The Ray-free parts of `sgtool batch`: run names, lists, run states, the summary, CLI errors."""

from __future__ import annotations

import csv
import io
import json
import sys
from pathlib import Path

import pytest

from sgtool.batch.job import FINISHED, INTERRUPTED, NEW, JobResult, one_line, run_state
from sgtool.batch.plan import make_specs, parse_exports, read_list, run_names
from sgtool.batch.summary import csv_text, markdown_text, write_summary
from sgtool.errors import ConfigError, DataError


def test_run_names_come_from_folder_names_deduplicated(tmp_path):
    seqs = [tmp_path / "a" / "office0", tmp_path / "b" / "office0", tmp_path / "office0-2",
            tmp_path / "my scene", tmp_path / "logs"]  # fmt: skip
    assert run_names(seqs) == ["office0", "office0-2", "office0-2-2", "my_scene", "logs-2"]
    specs = make_specs(seqs[:2], tmp_path / "out", cpus=3)
    assert [s.run_dir for s in specs] == [
        str(tmp_path / "out" / n) for n in ("office0", "office0-2")
    ]
    assert specs[1].log_path == str(tmp_path / "out" / "logs" / "office0-2.log")
    assert specs[0].cpus == 3


def test_read_list_skips_comments_and_resolves_relative_to_the_file(tmp_path):
    lst = tmp_path / "lists" / "scenes.txt"
    lst.parent.mkdir()
    lst.write_text("# Replica\nroom0\n\n  /data/office1  # absolute\n../up\n")
    assert read_list(lst) == [lst.parent / "room0", Path("/data/office1"), lst.parent / "../up"]
    with pytest.raises(ConfigError, match="no such file"):
        read_list(tmp_path / "missing.txt")
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(ConfigError, match="lists no sequence"):
        read_list(tmp_path / "empty.txt")


def test_parse_exports_checks_formats():
    assert parse_exports("mesh, ply,mesh") == ("mesh", "ply")
    assert parse_exports(None) == ()
    with pytest.raises(ConfigError, match="unknown format 'obj'"):
        parse_exports("ply,obj")
    with pytest.raises(ConfigError, match="--cpus-per-run must be >= 1"):
        make_specs([Path("x")], Path("o"), cpus=0)


def test_run_state_reads_checkpoint_and_metrics(tmp_path):
    run = tmp_path / "run"
    assert run_state(run, 10) == NEW
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"x")
    assert run_state(run, 10) == INTERRUPTED
    (run / "metrics.json").write_text(json.dumps({"frames": 8}))
    assert run_state(run, 10) == INTERRUPTED
    (run / "metrics.json").write_text(json.dumps({"frames": 10}))
    assert run_state(run, 10) == FINISHED
    (run / "metrics.json").write_text("{not json")
    assert run_state(run, 10) == INTERRUPTED


def test_one_line_keeps_user_messages_and_names_other_errors():
    assert one_line(DataError("bad depth\nsecond line")) == "bad depth"
    assert one_line(ValueError("boom")) == "ValueError: boom"
    assert one_line(RuntimeError()) == "RuntimeError"


def _results() -> list[JobResult]:
    return [
        JobResult("a", "done", ["slam"], None,
                  {"frames": 10, "seconds": 20.0, "ate_rmse_cm": 1.0, "psnr_db": 30.0,
                   "depth_l1_cm": 2.0, "miou": 90.0}),
        JobResult("b", "skipped", [], None,
                  {"frames": 20, "seconds": 40.0, "ate_rmse_cm": 3.0, "psnr_db": 20.0,
                   "depth_l1_cm": 4.0}),
        JobResult("c", "done", ["slam"], None,
                  {"frames": 30, "seconds": 90.0, "ate_rmse_cm": 8.0, "psnr_db": 25.0,
                   "depth_l1_cm": 6.0, "miou": 80.0}),
        JobResult("bad", "failed", [], "slam: cannot read depth | x", {}),
    ]  # fmt: skip


def test_summary_csv_has_one_row_per_sequence_then_mean_and_median():
    rows = list(csv.DictReader(io.StringIO(csv_text(_results()))))
    assert [r["name"] for r in rows] == ["a", "b", "c", "bad", "mean", "median"]
    assert [r["status"] for r in rows[:4]] == ["done", "skipped", "done", "failed"]
    assert rows[3]["error"] == "slam: cannot read depth | x" and rows[3]["frames"] == ""
    mean, median = rows[4], rows[5]
    assert float(mean["frames"]) == 20 and float(median["frames"]) == 20
    assert float(mean["seconds"]) == 50 and float(median["seconds"]) == 40
    assert float(mean["ate_rmse_cm"]) == pytest.approx(4.0) and float(median["ate_rmse_cm"]) == 3
    assert float(mean["miou"]) == 85 and float(median["miou"]) == 85  # b has no mIoU
    assert float(median["psnr_db"]) == 25


def test_summary_markdown_escapes_and_counts(tmp_path):
    md = markdown_text(_results())
    assert "4 sequences: 2 done, 1 skipped (already finished), 1 failed." in md
    assert "| bad | failed |" in md and "depth \\| x" in md
    assert "| **mean** | | 20 | 50.0 | 4.00 | 25.00 | 4.00 | 85.00 | |" in md
    csv_path, md_path = write_summary(tmp_path / "out", _results())
    assert md_path.read_text() == markdown_text(
        _results(), title=f"sgtool batch: {tmp_path / 'out'}"
    )
    assert csv_path.read_text() == csv_text(_results())


def test_cli_without_ray_says_so_in_one_line(sgtool_cli, monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    code, _, err = sgtool_cli("batch", str(tmp_path), "--out", str(tmp_path / "o"))
    assert code == 2
    assert err.strip() == (
        "error: sgtool batch needs Ray, an optional extra: pip install 'sgtool[ray]' "
        "(or: pip install ray)"
    )


def test_cli_bad_input_is_one_line_exit_2_before_any_work(sgtool_cli, tmp_path):
    out = tmp_path / "o"
    for args, msg in [
        ((), "no sequences"),
        ((str(tmp_path), "--set", "mapping.iteratios=3"), "did you mean mapping.iterations"),
        ((str(tmp_path), "--recipe", "synthtic"), "unknown recipe 'synthtic'"),
        ((str(tmp_path), "--export", "obj"), "unknown format 'obj'"),
        ((str(tmp_path), "--cpus-per-run", "0"), "--cpus-per-run must be >= 1"),
        ((str(tmp_path), "--cpus-per-run", "3", "--local-cpus", "2"), "more than the 2 CPUs"),
        ((str(tmp_path), "--local-cpus", "2", "--address", "auto"), "only without --address"),
        (("--list", str(tmp_path / "none.txt")), "no such file"),
    ]:
        code, _, err = sgtool_cli("batch", *args, "--out", str(out))
        assert code == 2, (args, err)
        assert err.startswith("error: ") and msg in err, (args, err)
        assert len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_ctrl_c_in_a_batch_exits_130(sgtool_cli, monkeypatch, tmp_path):
    import sgtool.commands.batch as batch_cmd

    def interrupted(**_):
        raise KeyboardInterrupt

    monkeypatch.setattr(batch_cmd, "run_batch", interrupted)
    code, _, _ = sgtool_cli("batch", str(tmp_path), "--out", str(tmp_path / "o"))
    assert code == 130
