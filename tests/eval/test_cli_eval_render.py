"""`sgtool eval` and `sgtool render` through the CLI on a small fake run."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from sgtool.cli import app
from sgtool.eval.views import render_view
from sgtool.run_folder import load_run, write_tum_trajectory


def _invoke(*args: str):
    return CliRunner().invoke(app, ["--device", "cpu", *args])


@pytest.mark.slow
def test_eval_cli_writes_metrics_and_report(fake_run):
    res = _invoke("eval", str(fake_run), "--every", "2", "--novel", "--backend", "reference")
    assert res.exit_code == 0, res.output
    assert "ATE RMSE" in res.output and "n/a (no LPIPS weights)" in res.output
    assert "authors'" in res.output
    m = json.loads((fake_run / "metrics.json").read_text())
    keys = ("ate_rmse_cm", "ate_mean_cm", "rpe_trans_rmse_cm", "psnr_db", "ms_ssim", "ssim",
            "depth_l1_cm", "miou", "miou_per_frame", "holdout_psnr_db", "novel_miou")  # fmt: skip
    for key in keys:
        assert isinstance(m[key], float), key
    rep = fake_run / "report"
    for name in ("report.md", "trajectory.png", "per_frame.png", "grid.png", "per_frame.json"):
        assert (rep / name).is_file() and (rep / name).stat().st_size > 0, name
    text = (rep / "report.md").read_text()
    assert "![Sample frames](grid.png)" in text and "Per-class IoU" in text
    assert cv2.imread(str(rep / "grid.png")) is not None


def test_eval_cli_no_report(fake_run):
    res = _invoke("eval", str(fake_run), "--no-report", "--backend", "reference")
    assert res.exit_code == 0, res.output
    assert not (fake_run / "report").exists()


def test_render_frame_and_poses_give_the_same_images(fake_run, tmp_path):
    out1, out2 = tmp_path / "f", tmp_path / "p"
    res = _invoke(
        "render", str(fake_run), "--frame", "2", "--out", str(out1), "--backend", "reference"
    )
    assert res.exit_code == 0, res.output
    run = load_run(fake_run)
    write_tum_trajectory(tmp_path / "poses.txt", [0.0], run.c2w[2:3])
    poses = str(tmp_path / "poses.txt")
    res = _invoke(
        "render", str(fake_run), "--poses", poses, "--out", str(out2), "--backend", "reference"
    )
    assert res.exit_code == 0, res.output
    a = cv2.imread(str(out1 / "rgb" / "00000.png")).astype(int)
    b = cv2.imread(str(out2 / "rgb" / "00000.png")).astype(int)
    # the TUM file stores 9 decimals, so a few pixels may differ by one grey level
    assert np.abs(a - b).max() <= 1 and (a != b).mean() < 0.01
    # 16-bit depth in millimetres, 0 where the map is empty
    view = render_view(run, run.c2w[2], backend="reference")
    d = cv2.imread(str(out1 / "depth" / "00000.png"), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16 and d.shape == (run.camera.height, run.camera.width)
    full = view.silhouette >= 0.5
    np.testing.assert_array_equal(
        d[full], np.round(view.depth[full].astype(np.float64) * 1000).astype(np.uint16)
    )
    assert (d[~full] == 0).all()
    lab = cv2.imread(str(out1 / "labels" / "00000.png"))[..., ::-1]
    ids = cv2.imread(str(out1 / "labels_id" / "00000.png"), cv2.IMREAD_UNCHANGED)
    colors = np.asarray(run.class_colors, np.uint8)
    np.testing.assert_array_equal(lab[full], colors[ids[full]])
    assert (out1 / "depth_vis" / "00000.png").is_file() and (out1 / "poses.txt").is_file()


def test_render_orbit_mp4(fake_run, tmp_path):
    out = tmp_path / "orbit"
    res = _invoke("render", str(fake_run), "--orbit", "3", "--mp4", "--out", str(out),
                  "--depth-scale", "6553.5", "--backend", "reference")  # fmt: skip
    assert res.exit_code == 0, res.output
    assert len(list((out / "rgb").glob("*.png"))) == 3
    cap = cv2.VideoCapture(str(out / "rgb.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    assert n == 3


@pytest.mark.parametrize(
    "args",
    [
        ["render", "{run}", "--out", "{tmp}/x"],  # no pose source
        ["render", "{run}", "--frame", "0", "--orbit", "2", "--out", "{tmp}/x"],  # two
        ["render", "{run}", "--frame", "99", "--out", "{tmp}/x"],  # out of range
        ["eval", "{tmp}/no_such_run"],
        ["eval", "{run}", "--every", "0"],
    ],
)
def test_user_errors_are_sgtool_errors(fake_run, tmp_path, args):
    from sgtool.errors import SgtoolError

    res = _invoke(*[a.format(run=fake_run, tmp=tmp_path) for a in args])
    assert isinstance(res.exception, SgtoolError), res.output


@pytest.mark.slow
def test_user_error_exit_code_2_from_console_script(tmp_path):
    cmd = [sys.executable, "-m", "sgtool.cli", "eval", str(tmp_path / "no_such_run")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("error: ") and "Traceback" not in proc.stderr


def test_render_width_height_and_scale(fake_run, tmp_path):
    """--width alone keeps the aspect; --scale 2 doubles each side, and its 2x2-averaged image
    matches the SLAM-resolution render; the intrinsics follow (same view, more pixels)."""
    run = load_run(fake_run)
    w, h = run.camera.width, run.camera.height
    base, big, wide = tmp_path / "base", tmp_path / "big", tmp_path / "wide"
    for out, extra in ((base, []), (big, ["--scale", "2"]), (wide, ["--width", str(3 * w)])):
        res = _invoke("render", str(fake_run), "--frame", "1", "--out", str(out),
                      "--backend", "reference", *extra)  # fmt: skip
        assert res.exit_code == 0, res.output
    a = cv2.imread(str(base / "rgb" / "00000.png")).astype(np.float64)
    b = cv2.imread(str(big / "rgb" / "00000.png")).astype(np.float64)
    assert a.shape == (h, w, 3) and b.shape == (2 * h, 2 * w, 3)
    assert cv2.imread(str(wide / "rgb" / "00000.png")).shape == (3 * h, 3 * w, 3)
    pooled = b.reshape(h, 2, w, 2, 3).mean((1, 3))
    assert np.abs(pooled - a).mean() < 6.0  # of 255: the same view, sampled finer
    res = _invoke("render", str(fake_run), "--frame", "1", "--out", str(tmp_path / "x"),
                  "--scale", "2", "--width", "10")  # fmt: skip
    assert "not both" in str(res.exception)


def test_eval_of_an_unfinished_run_says_how_many_frames_it_covers(synth_scene, tmp_path, make_run):
    """Issue 31: a checkpoint of 4 frames got a full table and nothing saying so."""
    from sgtool.data import open_sequence

    total = len(open_sequence(synth_scene))
    run = tmp_path / "run"
    make_run(synth_scene, run, frames=4)
    res = _invoke("eval", str(run), "--no-report", "--backend", "reference")
    assert res.exit_code == 0, res.output
    assert f"4 of {total} (unfinished)" in res.output
    m = json.loads((run / "metrics.json").read_text())
    assert (m["frames_processed"], m["frames_in_sequence"]) == (4, total)
    assert any(f"covers 4 of the sequence's {total} frames" in w for w in m["eval"]["warnings"])
    make_run(synth_scene, run)  # the whole sequence: no "unfinished"
    res = _invoke("eval", str(run), "--no-report", "--backend", "reference")
    assert res.exit_code == 0, res.output
    assert f"{total} of {total}" in res.output and "(unfinished)" not in res.output
    m = json.loads((run / "metrics.json").read_text())
    assert m["frames_processed"] == m["frames_in_sequence"] == total
