"""Every script in examples/ runs on a tiny synthetic scene and does what it says."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"
#: a few cheap SLAM iterations at 32x24: the examples are checked, not the tracker
FAST = ["device=cpu", "tracking.iterations=10", "mapping.iterations=5",
        "mapping.first_iterations=20", "checkpoint.every=0"]  # fmt: skip


def run_example(name: str, *args: object) -> str:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *map(str, args)],
        capture_output=True, text=True, env=env, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from sgtool.synth import SynthConfig, write_scene

    return write_scene(
        tmp_path_factory.mktemp("ex") / "scene", SynthConfig(frames=3, width=64, height=48, seed=2)
    )


@pytest.fixture(scope="module")
def run(scene, tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("ex_run") / "run"
    sets = [a for kv in FAST for a in ("--set", kv)]
    return out, run_example("slam_from_python.py", scene, out, *sets)


def test_every_example_is_tested():
    tested = {"slam_from_python.py", "render_view.py", "ply_pick_class.py", "convert_recording.py"}
    assert {p.name for p in EXAMPLES.glob("*.py")} == tested


def test_slam_from_python_writes_a_run(run):
    out, stdout = run
    metrics = json.loads(next(ln for ln in stdout.splitlines() if ln.startswith("{")))
    assert metrics["frames"] == 3
    assert [ln.split(":")[0] for ln in stdout.splitlines() if ln.startswith("frame ")] == [
        "frame 0", "frame 1", "frame 2",
    ]  # fmt: skip
    assert metrics["ate_rmse_cm"] < 2.0  # 3 frames of exact synthetic depth
    assert len((out / "trajectory.txt").read_text().splitlines()) == 3
    assert json.loads((out / "metrics.json").read_text())["frames"] == 3


def test_render_view_matches_the_api_render(run, tmp_path):
    from sgtool import api

    out, _ = run
    png = tmp_path / "view.png"
    stdout = run_example("render_view.py", out, png, "--frame", 2)
    img = cv2.imread(str(png))
    assert img.shape == (24, 64, 3)  # SLAM resolution 32x24: rgb | depth side by side
    loaded = api.open_run(out)
    view = api.render_view(loaded, loaded.c2w[2])
    want = cv2.cvtColor((255 * view.rgb).round().astype(np.uint8), cv2.COLOR_RGB2BGR)
    np.testing.assert_array_equal(img[:, :32], want)
    assert f"mean depth {view.depth[view.depth > 0].mean():.3f} m" in stdout


def test_ply_pick_class_keeps_exactly_that_class(run, tmp_path):
    from plyfile import PlyData

    from sgtool import api

    out, _ = run
    res = api.export_run(api.open_run(out), "ply")
    ply = res.paths[0]
    labels = PlyData.read(str(ply))["vertex"]["label"]
    wall = json.loads((ply.parent / "classes.json").read_text())["names"].index("wall")
    picked_path = tmp_path / "walls.ply"
    stdout = run_example("ply_pick_class.py", ply, "wall", picked_path)
    picked = PlyData.read(str(picked_path))["vertex"]
    assert len(picked) == int((labels == wall).sum()) > 0
    assert (picked["label"] == wall).all()
    assert f"{len(picked)} of {len(labels)} Gaussians" in stdout


def test_convert_recording_round_trips_through_the_folder_format(scene, tmp_path):
    from sgtool import api

    seq = api.open_sequence(scene)
    frames = [seq[i] for i in range(len(seq))]
    cam = seq.camera
    rec = {
        "rgb": np.stack([(255 * f.rgb).round().astype(np.uint8) for f in frames]),
        "depth_m": np.stack([f.depth_m for f in frames]),
        "K": np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]]),
        "c2w": np.stack([f.c2w for f in frames]),
        "labels": np.stack([f.labels for f in frames]),
    }
    np.savez(tmp_path / "rec.npz", **rec)
    stdout = run_example("convert_recording.py", tmp_path / "rec.npz", tmp_path / "seq")
    assert "3 frames, 64x48" in stdout and "format folder" in stdout
    back = api.open_sequence(tmp_path / "seq")
    assert back.format_name == "folder" and len(back) == 3
    assert (back.camera.fx, back.camera.cx) == pytest.approx((cam.fx, cam.cx))
    for f, g in zip(frames, back, strict=True):
        np.testing.assert_array_equal((255 * g.rgb).round(), (255 * f.rgb).round())
        np.testing.assert_allclose(g.depth_m, f.depth_m, atol=0.5e-3)  # millimetre storage
        np.testing.assert_array_equal(g.labels, f.labels)
        np.testing.assert_allclose(g.c2w, f.c2w, atol=1e-6)
