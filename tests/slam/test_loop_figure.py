"""The loop-closure figure (sgtool.slam.plots.plot_loop_correction) and ATE over frame ranges."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from sgtool.errors import ConfigError, RunFolderError
from sgtool.eval.ranges import ate_over_ranges, parse_range, run_trajectories
from sgtool.run_folder import write_tum_trajectory
from sgtool.slam.plots import plot_loop_correction

REPO = Path(__file__).resolve().parents[2]


def _circle(n: int = 120, radius: float = 1.0) -> np.ndarray:
    """[n, 4, 4] c2w on a horizontal circle (identity rotations)."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, 0, 3], c2w[:, 1, 3], c2w[:, 2, 3] = radius * np.cos(a), radius * np.sin(a), 1.5
    return c2w


def _drifted(gt: np.ndarray, rate_m: float) -> np.ndarray:
    """gt with a drift growing linearly: frame k is k x rate_m metres off in x."""
    out = gt.copy()
    out[:, 0, 3] += rate_m * np.arange(len(gt))
    return out


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, REPO / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_ate_over_ranges_aligns_once_and_splits_the_error():
    gt = _circle(100)
    move = np.eye(4)
    move[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.2, 0.5]))[0]
    move[:3, 3] = [1.0, -2.0, 0.5]
    est = move @ gt  # a rigid motion away: the alignment removes it
    est[50::2, 2, 3] += 0.02  # the second half +-2 cm in z, alternating
    est[51::2, 2, 3] -= 0.02
    rows = ate_over_ranges(est, gt, [(0, 50), (50, 100), (0, -1)])
    assert [r["frames"] for r in rows] == [50, 50, 100] and rows[2]["end"] == 100
    assert rows[0]["rmse_cm"] < 0.05
    assert rows[1]["rmse_cm"] == pytest.approx(2.0, rel=0.02)
    assert rows[1]["max_cm"] == pytest.approx(2.0, rel=0.03)
    assert rows[2]["rmse_cm"] == pytest.approx(np.sqrt(2.0), rel=0.02)
    idx = np.arange(100) + 300  # frame numbers other than the row numbers
    assert ate_over_ranges(est, gt, [(350, 400)], idx)[0]["rmse_cm"] == rows[1]["rmse_cm"]
    # raw: no alignment; a drift growing 1 mm a frame is k mm off at frame k
    drift = _drifted(gt, 0.001)
    first, second = ate_over_ranges(drift, gt, [(0, 50), (50, 100)], align="none")
    assert first["max_cm"] == pytest.approx(4.9) and second["max_cm"] == pytest.approx(9.9)
    want = np.sqrt(np.mean((0.1 * np.arange(50, 100)) ** 2))
    assert second["rmse_cm"] == pytest.approx(want)
    with pytest.raises(ValueError, match="unknown align"):
        ate_over_ranges(est, gt, [(0, 50)], align="first")
    assert np.isnan(ate_over_ranges(est, gt, [(500, 600)])[0]["rmse_cm"])
    assert parse_range("300:600") == (300, 600) and parse_range(":") == (0, -1)
    for bad in ("300", "5:2", "a:b"):
        with pytest.raises(ConfigError, match="frame range"):
            parse_range(bad)


def test_ate_of_a_run_folder_from_its_trajectory_files(tmp_path, capsys):
    gt = _circle(60)
    est = _drifted(gt, 0.001)
    ts = [i / 30 for i in range(60)]
    write_tum_trajectory(tmp_path / "trajectory.txt", ts, est)
    write_tum_trajectory(tmp_path / "trajectory_gt.txt", ts, gt)
    idx, e, g = run_trajectories(tmp_path)
    assert idx.tolist() == list(range(60))
    np.testing.assert_allclose(e[:, :3, 3], est[:, :3, 3], atol=1e-8)
    script = _script("ate_ranges")
    assert script.main([str(tmp_path), "--range", "0:30", "--range", "30:60"]) == 0
    out = capsys.readouterr().out.splitlines()
    first, second = ate_over_ranges(est, gt, [(0, 30), (30, 60)])
    raw = ate_over_ranges(est, gt, [(0, 30), (30, 60)], align="none")
    assert f"frames 0-29 (30): ATE RMSE aligned {first['rmse_cm']:.3f} cm" in out[0]
    assert f"frames 30-59 (30): ATE RMSE aligned {second['rmse_cm']:.3f} cm" in out[1]
    assert f"raw {raw[1]['rmse_cm']:.3f} cm (max 5.900)" in out[1]
    (tmp_path / "trajectory_gt.txt").unlink()
    with pytest.raises(RunFolderError, match="trajectory_gt.txt: missing"):
        run_trajectories(tmp_path)
    assert script.main([str(tmp_path)]) == 2
    assert "error: " in capsys.readouterr().err


def test_loop_figure_draws_before_after_and_ground_truth(tmp_path):
    gt = _circle(120)
    before = _drifted(gt, 0.002)  # 24 cm off at the end
    after = _drifted(gt, 0.00005)
    path = tmp_path / "loop.png"
    ate = plot_loop_correction(path, gt, before, after, loop_pairs=np.array([[110, 2]]))
    want = ate_over_ranges(before, gt, [(0, -1)])[0]["rmse_cm"]
    assert ate["ate_before_cm"] == pytest.approx(want, rel=1e-9)
    assert ate["ate_after_cm"] < 0.2 * ate["ate_before_cm"]
    img = cv2.imread(str(path))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 300
    # the three lines are drawn: red (before, dashed), blue (after), grey (truth)
    b, g, r = (img[..., k].astype(int) for k in range(3))
    assert ((r > 180) & (g < 80) & (b < 80)).sum() > 50  # C3 red
    assert ((b > 150) & (r < 80) & (g > 80) & (g < 160)).sum() > 50  # C0 blue
    assert ((g > 130) & (r < 80) & (b < 80)).sum() > 5  # C2 green loop edge
    with pytest.raises(ValueError, match="must all be"):
        plot_loop_correction(tmp_path / "x.png", gt, before[:10], after)


def test_loop_figure_script_compares_two_runs(tmp_path, capsys):
    gt = _circle(40)
    ts = [i / 30 for i in range(40)]
    for name, est in (("before", _drifted(gt, 0.001)), ("after", gt)):
        write_tum_trajectory(tmp_path / name / "trajectory.txt", ts, est)
        write_tum_trajectory(tmp_path / name / "trajectory_gt.txt", ts, gt)
    script = _script("loop_figure")
    out = tmp_path / "fig.png"
    assert script.main([str(tmp_path / "before"), str(tmp_path / "after"), str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert out.is_file() and res["ate_after_cm"] < 1e-6 and res["ate_before_cm"] > 0.5
    write_tum_trajectory(tmp_path / "after" / "trajectory.txt", ts[:20], gt[:20])
    assert script.main([str(tmp_path / "before"), str(tmp_path / "after"), str(out)]) == 2
    assert "hold different frames" in capsys.readouterr().err


def test_loop_edge_errors_scores_a_run_folders_loops_against_the_truth(tmp_path, capsys):
    import open3d as o3d

    gt = _circle(30)
    ts = [i / 30 for i in range(30)]
    write_tum_trajectory(tmp_path / "trajectory.txt", ts, gt)
    write_tum_trajectory(tmp_path / "trajectory_gt.txt", ts, gt)
    keyframes = list(range(0, 30, 5))
    frames = [{"index": i, "keyframe": i in keyframes} for i in range(30)]
    (tmp_path / "frames.jsonl").write_text("".join(json.dumps(f) + "\n" for f in frames))
    reg = o3d.pipelines.registration
    pg = reg.PoseGraph()
    for k in keyframes:
        pg.nodes.append(reg.PoseGraphNode(gt[k]))
    truth = np.linalg.inv(gt[0]) @ gt[25]  # node 5 (frame 25) -> node 0 (frame 0)
    off = truth.copy()
    off[:3, 3] += [0.06, 0.0, 0.0]  # 6 cm off: a false accept
    near = truth.copy()
    near[:3, 3] += [0.01, 0.0, 0.0]
    pg.edges.append(reg.PoseGraphEdge(0, 1, np.eye(4), np.eye(6), uncertain=False))  # odometry
    pg.edges.append(reg.PoseGraphEdge(5, 0, near, np.eye(6), uncertain=True))
    pg.edges.append(
        reg.PoseGraphEdge(4, 0, off @ np.linalg.inv(gt[25]) @ gt[20], np.eye(6), uncertain=True)
    )
    o3d.io.write_pose_graph(str(tmp_path / "posegraph.json"), pg)
    script = _script("loop_edge_errors")
    rows = script.edge_errors(tmp_path)
    assert [(r["source"], r["target"]) for r in rows] == [(25, 0), (20, 0)]
    np.testing.assert_allclose(rows[0]["error_cm"], 1.0, atol=1e-6)
    assert rows[1]["error_cm"] > 5.0
    assert script.main([str(tmp_path), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["loop_edges"] == 2 and res["false_accepts"] == 1
    (tmp_path / "posegraph.json").unlink()
    assert script.main([str(tmp_path)]) == 2
    assert "posegraph.json: missing" in capsys.readouterr().err
