"""`sgtool slam` through the CLI: one-line errors with exit 2, and a small end-to-end run."""

from __future__ import annotations

import json

import numpy as np
import pytest


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from sgtool.synth import SynthConfig, write_scene

    path = tmp_path_factory.mktemp("synth") / "s"
    write_scene(path, SynthConfig(frames=10, width=320, height=240, seed=7))
    return path


def test_recipe_typo_is_one_line_exit_2(sgtool_cli, scene, tmp_path):
    code, _, err = sgtool_cli("slam", str(scene), "--out", str(tmp_path / "r"),
                        "--recipe", "synthtic")  # fmt: skip
    assert code == 2
    assert err.startswith("error: unknown recipe 'synthtic' (did you mean synthetic?)")
    assert len(err.strip().splitlines()) == 1
    code, _, err = sgtool_cli("slam", str(scene), "--set", "mapping.iteratios=3")
    assert code == 2 and "did you mean mapping.iterations" in err


def test_missing_sequence_and_resume_without_run(sgtool_cli, tmp_path):
    code, _, err = sgtool_cli("slam", str(tmp_path / "nope"), "--out", str(tmp_path / "r"))
    assert code == 2 and err.startswith("error: ")
    (tmp_path / "empty").mkdir()
    empty = str(tmp_path / "empty")
    code, _, err = sgtool_cli("slam", str(tmp_path), "--out", empty, "--resume")
    assert code == 2 and "checkpoint.pt" in err


def test_labels_required_for_explicit_gt(sgtool_cli, tmp_path, tum_fr1_xyz):
    code, _, err = sgtool_cli("slam", str(tum_fr1_xyz), "--out", str(tmp_path / "r"),
                        "--semantics", "gt", "--max-frames", "2")  # fmt: skip
    assert code == 2 and "no semantic labels" in err


@pytest.mark.slow
def test_ten_synthetic_frames_end_to_end(sgtool_cli, scene, tmp_path):
    """CI end-to-end: 10 frames of `sgtool synth` at 160x120 through `sgtool slam`."""
    run = tmp_path / "run"
    code, out, err = sgtool_cli("slam", str(scene), "--out", str(run),
                          "--recipe", "synthetic", "--json", "--profile")  # fmt: skip
    assert code == 0, err
    assert json.loads(out)["frames"] == 10  # --profile keeps stdout JSON, its table is on stderr
    m = json.loads((run / "metrics.json").read_text())
    for name in ("config.toml", "trajectory.txt", "trajectory_gt.txt", "checkpoint.pt"):
        assert (run / name).is_file()
    assert list((run / "plots").glob("*.png"))
    assert m["frames"] == 10 and m["resolution"] == [160, 120]
    assert m["ate_rmse_cm"] < 1.5
    assert m["psnr_db"] > 26.0
    assert m["miou"] > 85.0
    assert m["depth_l1_cm"] < 3.0
    # the synthetic recipe runs bundle adjustment (its [ba] section): once, after frame 9
    assert 0.0 < m["ba_seconds"] < m["seconds"]
    t = m["timing_s"]
    assert sum(t.values()) == pytest.approx(m["seconds"], rel=1e-9)
    assert t["track_render"] > 0 and t["map_backward"] > 0 and t["ba"] > 0.0
    rows = {line.split()[0]: line.split() for line in err.splitlines() if line.strip()}
    assert float(rows["map_backward"][1]) == pytest.approx(t["map_backward"], abs=0.006)
    assert float(rows["total"][1]) == pytest.approx(m["seconds"], abs=0.006)
    est = np.loadtxt(run / "trajectory.txt")
    assert est.shape == (10, 8)
