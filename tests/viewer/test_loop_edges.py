"""Pose-graph loop edges (RUN/posegraph.json, Open3D's format) in the viewer scene and server."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from sgtool.errors import RunFolderError
from sgtool.run_folder import load_run
from sgtool.viewer.posegraph import load_loop_edges
from sgtool.viewer.scene import scene_from_run

from ..export.make_run import corner_run


def _write_graph(path, node_c2w, edges):
    """An Open3D pose graph: nodes = c2w, edges = (source, target, uncertain)."""
    g = o3d.pipelines.registration.PoseGraph()
    for c2w in node_c2w:
        g.nodes.append(o3d.pipelines.registration.PoseGraphNode(np.asarray(c2w)))
    for s, t, uncertain in edges:
        rel = np.linalg.inv(node_c2w[t]) @ node_c2w[s]
        g.edges.append(
            o3d.pipelines.registration.PoseGraphEdge(s, t, rel, np.eye(6), uncertain=uncertain)
        )
    o3d.io.write_pose_graph(str(path), g)  # returns None in this Open3D build
    assert path.is_file()


@pytest.fixture
def corner(tmp_path):
    return corner_run(tmp_path / "run")


def test_loop_edges_join_the_keyframes_of_the_drawn_trajectory(corner):
    run_dir, s = corner
    run = load_run(run_dir)
    assert run.keyframes == [0, 1, 2]
    # the graph's own node poses are 5 cm off: the edges must sit on the run's poses
    nodes = s.c2w.astype(np.float64).copy()
    nodes[:, :3, 3] += 0.05
    _write_graph(run_dir / "posegraph.json", nodes, [(0, 1, False), (1, 2, False), (2, 0, True)])
    sc = scene_from_run(run)
    assert sc.loop_edges.shape == (1, 2, 3) and sc.loop_edges.dtype == np.float32
    np.testing.assert_allclose(sc.loop_edges[0, 0], run.c2w[2, :3, 3], atol=1e-6)
    np.testing.assert_allclose(sc.loop_edges[0, 1], run.c2w[0, :3, 3], atol=1e-6)
    edges = load_loop_edges(run_dir / "posegraph.json", run.c2w, run.keyframes)
    assert edges.frames.tolist() == [[2, 0]]
    # keyframes that do not match the graph: drawn at the graph's own poses
    other = load_loop_edges(run_dir / "posegraph.json", run.c2w, [0, 1])
    np.testing.assert_allclose(other.segments[0, 0], nodes[2, :3, 3], atol=1e-6)
    assert other.frames.tolist() == [[-1, -1]]


def test_a_run_without_a_pose_graph_or_loops_has_no_edges(corner):
    run_dir, s = corner
    assert scene_from_run(load_run(run_dir)).loop_edges.shape == (0, 2, 3)
    _write_graph(run_dir / "posegraph.json", s.c2w.astype(np.float64), [(0, 1, False)])
    assert scene_from_run(load_run(run_dir)).loop_edges.shape == (0, 2, 3)


@pytest.mark.parametrize(
    ("text", "message"),
    [("{not json", "unreadable pose graph"), ("", "unreadable pose graph")],
)
def test_a_broken_pose_graph_names_the_file(corner, text, message):
    run_dir, _ = corner
    (run_dir / "posegraph.json").write_text(text)
    with pytest.raises(RunFolderError, match=rf"posegraph\.json: {message}"):
        scene_from_run(load_run(run_dir))


def test_an_edge_to_a_missing_node_is_an_error(corner, tmp_path):
    run_dir, s = corner
    g = o3d.pipelines.registration.PoseGraph()
    g.nodes.append(o3d.pipelines.registration.PoseGraphNode(np.eye(4)))
    g.edges.append(
        o3d.pipelines.registration.PoseGraphEdge(0, 5, np.eye(4), np.eye(6), uncertain=True)
    )
    o3d.io.write_pose_graph(str(run_dir / "posegraph.json"), g)
    with pytest.raises(RunFolderError, match="joins nodes 0 and 5 but the graph has 1 nodes"):
        load_loop_edges(run_dir / "posegraph.json")


def test_the_server_draws_loop_edges_as_a_layer(corner):
    pytest.importorskip("viser", reason="the viewer needs viser (pip install 'sgtool[viz]')")
    from sgtool.viewer.server import LOOP_LAYER, MapViewer

    run_dir, s = corner
    _write_graph(run_dir / "posegraph.json", s.c2w.astype(np.float64), [(2, 0, True)])
    scene = scene_from_run(load_run(run_dir))
    v = MapViewer(port=0)
    try:
        v.show(scene)
        assert v._loop_node is not None
        np.testing.assert_allclose(np.asarray(v._loop_node.points), scene.loop_edges, atol=1e-6)
        assert LOOP_LAYER in v._layer_boxes and v._layer_boxes[LOOP_LAYER].label == "loop edges"
        assert "1 loop edges" in v._info.content
        v.set_layer_visible(LOOP_LAYER, False)
        assert v._layer_nodes[LOOP_LAYER].visible is False
        scene.loop_edges = np.zeros((0, 2, 3), np.float32)  # a redraw without loops removes them
        v.show(scene)
        assert v._loop_node is None
    finally:
        v.stop()
