"""The keyframe pose graph on toy graphs: a correct loop removes drift, a wrong one is pruned."""

from __future__ import annotations

import numpy as np
import pytest

from sgtool.slam.loop.graph import KeyframeGraph, LoopEdge, write_pose_graph

pytest.importorskip("open3d")


def _rot_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    r = np.eye(4)
    r[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return r


def _circle(n: int = 24, radius: float = 1.0) -> list[np.ndarray]:
    """Ground-truth c2w on a circle (camera looking outwards), keyframe k at 360 k / n deg."""
    out = []
    for k in range(n):
        p = _rot_z(360.0 * k / n)
        p[:3, 3] = p[:3, :3] @ np.array([radius, 0.0, 0.0])
        out.append(p)
    return out


def _drifted(gt: list[np.ndarray], deg_per_step: float = 0.4) -> list[np.ndarray]:
    """Chain the true relative motions with a small rotation bias per step (odometry drift)."""
    est = [gt[0].copy()]
    for a, b in zip(gt, gt[1:], strict=False):
        rel = np.linalg.inv(a) @ b
        est.append(est[-1] @ _rot_z(deg_per_step) @ rel)
    return est


def _graph(n: int) -> KeyframeGraph:
    g = KeyframeGraph()
    for k in range(n):
        g.add_keyframe(10 * k, np.eye(6) * 1e3)
    return g


def _err(est: dict[int, np.ndarray], gt: list[np.ndarray]) -> np.ndarray:
    return np.array([np.linalg.norm(est[10 * k][:3, 3] - gt[k][:3, 3]) for k in range(len(gt))])


def _loop(gt, src: int, tgt: int, T=None) -> LoopEdge:
    if T is None:
        T = np.linalg.inv(gt[tgt]) @ gt[src]
    return LoopEdge(10 * src, 10 * tgt, T, np.eye(6) * 1e3)


def test_no_loop_keeps_poses_exactly():
    gt = _circle()
    est = _drifted(gt)
    g = _graph(len(gt))
    c2w = {10 * k: p for k, p in enumerate(est)}
    sol = g.optimise(c2w)
    for k, p in c2w.items():
        np.testing.assert_array_equal(sol.c2w[k], p)


def test_correct_loop_pulls_the_drift_out():
    gt = _circle()
    est = _drifted(gt)
    c2w = {10 * k: p for k, p in enumerate(est)}
    before = _err(c2w, gt)
    g = _graph(len(gt))
    g.add_loop(_loop(gt, len(gt) - 1, 0))
    sol = g.optimise(c2w)
    after = _err(sol.c2w, gt)
    assert not sol.pruned and len(sol.kept) == 1
    assert before.max() > 0.1  # 9.2 deg of accumulated heading error: ~15 cm at the end
    assert after.max() < 0.25 * before.max()
    assert np.sqrt((after**2).mean()) < 0.25 * np.sqrt((before**2).mean())
    np.testing.assert_allclose(sol.c2w[0], est[0], atol=1e-9)  # the reference node is fixed


def test_wrong_loop_is_pruned_and_changes_nothing():
    gt = _circle()
    est = _drifted(gt)
    c2w = {10 * k: p for k, p in enumerate(est)}
    good = _graph(len(gt))
    good.add_loop(_loop(gt, len(gt) - 1, 0))
    ref = good.optimise(c2w)

    wrong = np.linalg.inv(gt[3]) @ gt[14] @ _rot_z(40.0)  # a false match, far from the truth
    wrong[:3, 3] += [0.6, -0.4, 0.3]
    both = _graph(len(gt))
    both.add_loop(_loop(gt, len(gt) - 1, 0))
    both.add_loop(_loop(gt, 14, 3, wrong))
    sol = both.optimise(c2w)
    assert [(e.source, e.target) for e in sol.pruned] == [(140, 30)]
    assert both.loops[1].pruned and not both.loops[0].pruned
    for k in c2w:
        assert np.linalg.norm(sol.c2w[k][:3, 3] - ref.c2w[k][:3, 3]) < 1e-3

    only_wrong = _graph(len(gt))
    only_wrong.add_loop(_loop(gt, 14, 3, wrong))
    sol = only_wrong.optimise(c2w)
    assert len(sol.pruned) == 1
    for k, p in c2w.items():
        np.testing.assert_array_equal(sol.c2w[k], p)
    assert only_wrong.optimise(c2w).pruned == []  # a pruned edge is not tried again


def test_state_dict_round_trip_and_open3d_file(tmp_path):
    import open3d as o3d

    gt = _circle(6)
    g = _graph(6)
    g.add_loop(_loop(gt, 5, 0))
    back = KeyframeGraph.from_state_dict(g.state_dict())
    assert back.ids == g.ids and len(back.loops) == 1
    np.testing.assert_array_equal(back.loops[0].T_target_source, g.loops[0].T_target_source)
    c2w = {10 * k: p for k, p in enumerate(gt)}
    write_pose_graph(tmp_path / "posegraph.json", g, c2w)
    pg = o3d.io.read_pose_graph(str(tmp_path / "posegraph.json"))
    assert len(pg.nodes) == 6 and len(pg.edges) == 6
    np.testing.assert_allclose(np.asarray(pg.nodes[3].pose), gt[3], atol=1e-9)
    assert [e.uncertain for e in pg.edges] == [False] * 5 + [True]
    assert not list(tmp_path.glob("*.tmp*"))


def test_bad_edges_are_refused():
    g = _graph(3)
    with pytest.raises(ValueError, match="not after"):
        g.add_keyframe(5)
    with pytest.raises(ValueError, match="not in the graph"):
        g.add_loop(LoopEdge(99, 0, np.eye(4), np.eye(6)))
