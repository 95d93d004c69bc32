"""`sgtool demo`: synth -> slam -> export -> compare, end to end on a tiny scene."""

from __future__ import annotations

import json
import sys

import pytest

from sgtool.cli import main


@pytest.mark.slow
def test_demo_writes_run_exports_and_comparison(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(sys, "argv", ["sgtool", "demo", "--out", str(tmp_path), "--frames", "4"])
    try:
        main()
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    out = capsys.readouterr().out
    assert code == 0, out
    run = tmp_path / "run"
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["frames"] == 4
    assert metrics["ate_rmse_cm"] < 1.5
    assert metrics["psnr_db"] > 26
    for name in ("gaussians.ply", "mesh.ply", "mesh_semantic.ply", "classes.json"):
        assert (run / "export" / name).stat().st_size > 0, name
    comparison = json.loads((run / "compare" / "compare.json").read_text())
    # the map is built from exact synthetic depth: the mesh lies within ~1 cm of the GT surface
    assert comparison["accuracy_cm"] < 2.0
    assert comparison["precision"] > 90.0
    assert "demo done" in out
