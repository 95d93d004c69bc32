"""MeshLab point cloud: pymeshlab (MeshLab's own library) reads counts, colours and labels."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sgtool.errors import ConfigError
from sgtool.export.points import write_points_ply


def _data(n: int = 300, seed: int = 0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 3)), rng.random((n, 3)), rng.integers(-1, 3, n)


def _load(path):
    """pymeshlab's view of the file (the MeshSet is returned too: the mesh lives in it)."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(path))
    return ms, ms.current_mesh()


def test_rgb_points_in_pymeshlab(tmp_path):
    pts, rgb, labels = _data()
    path = write_points_ply(tmp_path / "p.ply", pts, rgb, labels, ["a", "b", "c"], None)
    _ms, m = _load(path)
    assert m.vertex_number() == len(pts) and m.face_number() == 0
    np.testing.assert_allclose(m.vertex_matrix(), pts.astype(np.float32), atol=1e-6)
    got = np.rint(m.vertex_color_matrix()[:, :3] * 255).astype(int)
    np.testing.assert_array_equal(got, np.rint(rgb * 255).astype(int))
    # the label is MeshLab's per-vertex scalar ("quality")
    assert m.has_vertex_scalar()
    np.testing.assert_array_equal(m.vertex_scalar_array(), labels)
    legend = json.loads((tmp_path / "classes.json").read_text())
    assert legend["names"] == ["a", "b", "c"] and len(legend["colors"]) == 3


def test_semantic_points_in_pymeshlab(tmp_path):
    pts, rgb, labels = _data()
    colors = [(255, 0, 0), (0, 255, 0), (0, 0, 255)]
    path = write_points_ply(
        tmp_path / "p.ply", pts, rgb, labels, ["a", "b", "c"], colors, color="semantic"
    )
    _ms, m = _load(path)
    got = np.rint(m.vertex_color_matrix()[:, :3] * 255).astype(int)
    table = np.array(colors + [(128, 128, 128)])  # -1 -> grey
    np.testing.assert_array_equal(got, table[labels])


def test_semantic_needs_labels_and_known_mode(tmp_path):
    pts, rgb, _ = _data(10)
    with pytest.raises(ConfigError, match="needs labels"):
        write_points_ply(tmp_path / "p.ply", pts, rgb, None, color="semantic")
    with pytest.raises(ConfigError, match="unknown --color"):
        write_points_ply(tmp_path / "p.ply", pts, rgb, None, color="depth")
    assert not (tmp_path / "p.ply").exists()
