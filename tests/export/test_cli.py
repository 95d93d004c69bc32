"""`sgtool export` and `sgtool compare` through the CLI.

Happy paths use typer's CliRunner (in-process, fast); bad input runs the real console script
in subprocesses, since only it maps errors to `error: ...` + exit 2.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sgtool.cli import app
from sgtool.export.meshio import MeshData, write_mesh_ply
from sgtool.run_folder import load_run

from .make_run import corner_gt_mesh, corner_run

SGTOOL = Path(sys.executable).with_name("sgtool")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return corner_run(tmp_path_factory.mktemp("cli") / "run")[0]


def test_export_all_formats_and_compare(run_dir, tmp_path):
    import pycolmap
    from plyfile import PlyData

    runner = CliRunner()
    for fmt in ("ply", "points", "mesh", "colmap"):
        res = runner.invoke(app, ["export", str(run_dir), "--format", fmt])
        assert res.exit_code == 0, res.output
        assert "wrote" in res.output
    ex = run_dir / "export"
    n = len(load_run(run_dir).map)
    assert len(PlyData.read(str(ex / "gaussians.ply"))["vertex"]) == n
    assert len(PlyData.read(str(ex / "points.ply"))["vertex"]) == n
    assert (ex / "mesh.ply").is_file() and (ex / "mesh_semantic.ply").is_file()
    assert pycolmap.Reconstruction(str(ex / "colmap")).num_images() == 3
    res = runner.invoke(
        app, ["export", str(run_dir), "-f", "points", "--color", "semantic", "--out", str(tmp_path)]
    )
    assert res.exit_code == 0, res.output
    assert (tmp_path / "points.ply").is_file() and (tmp_path / "classes.json").is_file()

    gt = write_mesh_ply(tmp_path / "gt.ply", corner_gt_mesh())
    res = runner.invoke(
        app, ["compare", str(run_dir), "--gt", str(gt), "--samples", "20000", "--seed", "1"]
    )
    assert res.exit_code == 0, res.output
    assert "accuracy (cm)" in res.output and "F-score" in res.output and "wall" in res.output
    m = json.loads((run_dir / "compare" / "compare.json").read_text())
    assert m["pred"].endswith("mesh_semantic.ply") and m["alignment"] is None
    assert m["accuracy_cm"] < 1.0
    # labels are right wherever there is surface (recall is capped by the unseen floor part)
    assert m["per_class"]["floor"]["precision"] > 95 and m["per_class"]["wall"]["precision"] > 95
    assert (run_dir / "compare" / "heatmap_accuracy.ply").is_file()
    # a mesh file as the prediction, output folder given
    res = runner.invoke(
        app, ["compare", str(ex / "mesh.ply"), "--gt", str(gt), "--samples", "5000",
              "--out", str(tmp_path / "c2")],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    m2 = json.loads((tmp_path / "c2" / "compare.json").read_text())
    assert "miou" not in m2 and abs(m2["accuracy_cm"] - m["accuracy_cm"]) < 0.2


def test_compare_makes_the_mesh_of_a_run(tmp_path):
    run, scene = corner_run(tmp_path / "run")
    gt = write_mesh_ply(tmp_path / "gt.ply", corner_gt_mesh())
    res = CliRunner().invoke(app, ["compare", str(run), "--gt", str(gt), "--samples", "5000"])
    assert res.exit_code == 0, res.output
    assert "extracting the mesh" in res.output
    assert (run / "export" / "mesh.ply").is_file()


def test_export_defaults_to_the_newest_run(tmp_path, monkeypatch):
    import os

    old, _ = corner_run(tmp_path / "runs" / "old", semantic=False)
    new, _ = corner_run(tmp_path / "runs" / "new", semantic=False)
    os.utime(old / "checkpoint.pt", (1, 1))
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, ["export", "--format", "mesh"])
    assert res.exit_code == 0, res.output
    assert "using the newest run folder: runs/new" in res.output
    assert "no classifier" in res.output  # no semantic mesh without labels
    assert (new / "export" / "mesh.ply").is_file() and not (old / "export").exists()
    assert not (new / "export" / "mesh_semantic.ply").exists()


def _main(monkeypatch, capsys, args: list[str]) -> tuple[int, str]:
    """Run the console-script entry point ``sgtool.cli.main`` in-process."""
    from sgtool.cli import main

    monkeypatch.setattr(sys, "argv", ["sgtool", *args])
    with pytest.raises(SystemExit) as exc:
        main()
    return exc.value.code, capsys.readouterr().err


def _bad_cases(run_dir: Path, tmp_path: Path) -> tuple[dict, dict, Path, Path]:
    empty_run = tmp_path / "no_ckpt"
    empty_run.mkdir()
    notes = tmp_path / "notes.ply"
    notes.write_text("just text\n")
    pts = write_mesh_ply(tmp_path / "pts.ply", MeshData(np.zeros((4, 3)), np.zeros((0, 3), int)))
    gt = write_mesh_ply(tmp_path / "gt.ply", corner_gt_mesh())
    out = tmp_path / "out"
    cases = {
        "missing_gt": ["compare", str(run_dir), "--gt", str(tmp_path / "nope.ply"),
                       "--out", str(out / "a")],
        "non_mesh_gt": ["compare", str(run_dir), "--gt", str(notes), "--out", str(out / "b")],
        "empty_mesh": ["compare", str(pts), "--gt", str(gt), "--out", str(out / "c")],
        "no_checkpoint": ["export", str(empty_run), "--format", "ply",
                          "--out", str(out / "d.ply")],
        "unknown_format": ["export", str(run_dir), "--format", "obj", "--out", str(out / "e")],
        "bad_color": ["export", str(run_dir), "-f", "points", "--color", "depth",
                      "--out", str(out / "f.ply")],
        "compare_no_ckpt": ["compare", str(empty_run), "--gt", str(gt)],
    }  # fmt: skip
    expect = {
        "missing_gt": "no such GT mesh",
        "non_mesh_gt": "not a PLY GT mesh",
        "empty_mesh": "has no triangles",
        "no_checkpoint": "checkpoint.pt: missing",
        "unknown_format": "unknown export format 'obj'",
        "bad_color": "unknown --color 'depth'",
        "compare_no_ckpt": "checkpoint.pt: missing",
    }
    return cases, expect, out, empty_run


def _check(name: str, code: int, err: str, expect: dict) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, (name, err)
    assert len(lines) == 1 and lines[0].startswith("error: "), (name, err)
    assert expect[name] in lines[0], (name, lines[0])


def test_bad_input_exits_2_with_one_line(run_dir, tmp_path, monkeypatch, capsys):
    """Each case: exit 2, one `error:` line on stderr, nothing (half-)written at the target."""
    cases, expect, out, empty_run = _bad_cases(run_dir, tmp_path)
    for name, args in cases.items():
        _check(name, *_main(monkeypatch, capsys, args), expect)
    assert not out.exists()
    assert not (empty_run / "compare").exists() and list(empty_run.iterdir()) == []


@pytest.mark.slow
def test_bad_input_through_the_console_script(run_dir, tmp_path):
    """The installed `sgtool` script itself (two cases, in parallel: ~2 interpreter starts)."""
    cases, expect, out, _ = _bad_cases(run_dir, tmp_path)
    procs = {
        k: subprocess.Popen(
            [str(SGTOOL), *cases[k]], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for k in ("non_mesh_gt", "unknown_format")
    }
    for k, p in procs.items():
        _, err = p.communicate(timeout=120)
        _check(k, p.returncode, err, expect)
    assert not out.exists()


def test_run_alignment_recovers_a_rigid_offset(tmp_path):
    """A run whose whole SLAM frame is rotated/shifted by E: both alignments return inv(E)."""
    from sgtool.api import align as run_alignment

    from .make_run import look_at, write_run

    c2w_gt = np.stack([look_at((i * 0.3, -1.0, 1.0), (1.0, 2.0, 0.5)) for i in range(5)])
    a = np.radians(7.0)
    E = np.eye(4)  # noqa: N806
    E[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    E[:3, 3] = [0.1, -0.05, 0.2]
    est = E @ c2w_gt
    rng = np.random.default_rng(0)
    est[1:, :3, 3] += rng.normal(scale=0.002, size=(4, 3))  # a little tracking noise
    from .make_run import corner_scene

    s = corner_scene(spacing=0.2)
    run = write_run(tmp_path / "run", s.gmap, est, s.camera, gt_c2w=c2w_gt)
    np.testing.assert_allclose(run_alignment(run, est, "first"), np.linalg.inv(E), atol=1e-9)
    np.testing.assert_allclose(run_alignment(run, est, "trajectory"), np.linalg.inv(E), atol=5e-3)
    assert run_alignment(run, est, "none") is None
    assert run_alignment(run, c2w_gt, "first") is None  # already in the GT frame


def test_unwritable_outputs_are_one_line_and_leave_the_run_intact(run_dir, tmp_path, monkeypatch,
                                                                   capsys):  # fmt: skip
    """--out under a file, --out naming a file, a full disk: exit 2, one `error:` line naming
    the path, the run folder and the user's file untouched (export, compare, render, eval)."""
    from sgtool import files

    blocker = tmp_path / "notes.txt"
    blocker.write_text("mine\n")
    gt = write_mesh_ply(tmp_path / "gt.ply", corner_gt_mesh())
    before = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()}
    cases = {
        "export_under_file": (["export", str(run_dir), "--out", str(blocker / "g.ply")],
                              str(blocker)),
        "colmap_onto_file": (["export", str(run_dir), "--format", "colmap", "--out",
                              str(blocker)], "is a file"),
        "render_under_file": (["render", str(run_dir), "--frame", "0", "--out",
                               str(blocker / "v")], str(blocker)),
        "compare_under_file": (["compare", str(gt), "--gt", str(gt), "--samples", "500",
                                "--out", str(blocker / "c")], str(blocker)),
    }  # fmt: skip
    for name, (args, needle) in cases.items():
        code, err = _main(monkeypatch, capsys, args)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), (name, err)
        assert needle in lines[0] and "Traceback" not in err, (name, lines[0])
    assert blocker.read_text() == "mine\n"

    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(files.os, "fsync", full)
    code, err = _main(monkeypatch, capsys, ["export", str(run_dir), "--out", str(tmp_path / "x")])
    assert code == 2 and "No space left on device" in err and str(tmp_path / "x") in err
    assert not (tmp_path / "x").exists() or not list((tmp_path / "x").iterdir())
    assert {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()} == before
