"""Reconstruction metrics: sampling, accuracy/completion/F-score, per-class IoU, heat maps."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sgtool.errors import DataError
from sgtool.eval.reconstruction import (
    compare_meshes,
    heatmap_colors,
    sample_surface,
    write_comparison,
)
from sgtool.export.meshio import MeshData, read_mesh, write_mesh_ply


def grid(origin, u, v, n: int = 8, label: int = 0) -> MeshData:
    """A rectangle origin + [0,1] u + [0,1] v as an n x n grid of triangle pairs."""
    o, u, v = (np.asarray(a, dtype=np.float64) for a in (origin, u, v))
    a, b = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1), indexing="ij")
    verts = o + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    faces = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    return MeshData(verts, faces, None, np.full(len(verts), label, np.int64))


def join(*meshes: MeshData, names=None) -> MeshData:
    off = np.cumsum([0] + [m.num_vertices for m in meshes])[:-1]
    return MeshData(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.faces + o for m, o in zip(meshes, off, strict=True)]),
        None,
        np.concatenate([m.labels for m in meshes]),
        names,
    )


def corner() -> MeshData:
    """Floor 2 x 2 m (class 0) + wall 2 x 1.5 m (class 1): areas 4 and 3."""
    floor = grid((0, 0, 0), (2, 0, 0), (0, 2, 0), label=0)
    wall = grid((0, 2, 0), (2, 0, 0), (0, 0, 1.5), label=1)
    return join(floor, wall, names=["floor", "wall"])


def test_sampling_is_area_weighted_on_surface_and_seeded():
    m = corner()
    s = sample_surface(m, 40_000, seed=3)
    on_floor = np.abs(s.points[:, 2]) < 1e-12
    on_wall = np.abs(s.points[:, 1] - 2) < 1e-12
    assert (on_floor | on_wall).all()  # every sample lies on the surface
    assert abs(on_floor.mean() - 4 / 7) < 0.01  # areas 4 : 3
    assert (s.labels[on_floor & ~on_wall] == 0).all() and (s.labels[on_wall & ~on_floor] == 1).all()
    # uniform within the floor: each quadrant holds a quarter of its samples
    fp = s.points[on_floor]
    assert abs(((fp[:, 0] < 1) & (fp[:, 1] < 1)).mean() - 0.25) < 0.015
    np.testing.assert_array_equal(
        sample_surface(m, 100, seed=3).points, sample_surface(m, 100, seed=3).points
    )
    assert not np.array_equal(sample_surface(m, 100, 1).points, sample_surface(m, 100, 2).points)


def test_mesh_against_itself():
    m = corner()
    met, arrays = compare_meshes(m, m, samples=20_000)
    assert met["accuracy_cm"] < 1e-4 and met["completion_cm"] < 1e-4
    assert met["fscore"] == 100.0 and met["completion_ratio"] == 100.0
    assert met["miou"] == 100.0 and met["per_class"]["wall"]["iou"] == 100.0
    assert arrays["pred_vertex_dist"].max() < 1e-6


def test_plane_shifted_2cm_along_its_normal():
    gt = grid((0, 0, 0), (3, 0, 0), (0, 3, 0))
    pred = gt.translated([0, 0, 0.02])
    met, _ = compare_meshes(pred, gt, samples=20_000)
    assert abs(met["accuracy_cm"] - 2.0) < 0.2 and abs(met["completion_cm"] - 2.0) < 0.2
    assert met["precision"] == met["recall"] == met["fscore"] == 100.0
    tight, _ = compare_meshes(pred, gt, samples=5_000, threshold=0.01)
    assert tight["precision"] == tight["recall"] == tight["fscore"] == 0.0
    assert tight["completion_ratio"] == 100.0  # always at 5 cm


def test_partial_prediction_completion_and_precision():
    """Prediction = the floor only: accuracy 0, recall = floor share, completion from walls."""
    gt = corner()
    pred = grid((0, 0, 0), (2, 0, 0), (0, 2, 0), label=0)
    pred.class_names = ["floor", "wall"]
    met, _ = compare_meshes(pred, gt, samples=40_000)
    assert met["accuracy_cm"] < 1e-4 and met["precision"] == 100.0
    # GT wall samples within 5 cm of the floor: those with z <= 0.05 -> 3 * (0.05/1.5) / 7
    expect_recall = 100 * (4 + 3 * 0.05 / 1.5) / 7
    assert abs(met["recall"] - expect_recall) < 1.0
    # mean distance of wall points to the floor plane edge = mean z = 0.75 m, over 3/7 of GT
    assert abs(met["completion_cm"] - 100 * 0.75 * 3 / 7) < 2.0
    assert met["per_class"]["floor"]["iou"] == pytest.approx(100.0)
    assert met["per_class"]["wall"]["iou"] == 0.0 and met["miou"] == pytest.approx(50.0)


def test_per_class_iou_with_wrong_labels():
    """Wall predicted as floor: floor P = 4/7, R = 1 -> IoU 4/7; wall IoU 0."""
    gt = corner()
    pred = corner()
    pred.labels = np.zeros_like(pred.labels)
    met, _ = compare_meshes(pred, gt, samples=40_000)
    assert met["accuracy_cm"] < 1e-4
    floor = met["per_class"]["floor"]
    assert abs(floor["precision"] - 100 * 4 / 7) < 1.0 and floor["recall"] == 100.0
    assert abs(floor["iou"] - 100 * 4 / 7) < 1.0
    assert met["per_class"]["wall"]["iou"] == 0.0
    assert abs(met["miou"] - 100 * 2 / 7) < 0.5


def test_labels_matched_by_class_name():
    gt = corner()
    pred = corner()
    pred.labels = 1 - pred.labels  # ids swapped ...
    pred.class_names = ["wall", "floor"]  # ... and so are the names: same semantics
    met, _ = compare_meshes(pred, gt, samples=10_000)
    assert met["miou"] == 100.0


def test_write_comparison_heatmaps(tmp_path):
    import pymeshlab

    gt = grid((0, 0, 0), (3, 0, 0), (0, 3, 0))
    pred = gt.translated([0, 0, 0.02])
    met = write_comparison(tmp_path / "cmp", pred, gt, samples=5_000, threshold=0.05)
    saved = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert saved["accuracy_cm"] == pytest.approx(met["accuracy_cm"])
    legend = saved["heatmaps"]["legend"]
    assert legend["max_cm"] == 5.0 and legend["stops"][0][0] == 0.0
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(saved["heatmaps"]["accuracy"])
    m = ms.current_mesh()
    assert m.vertex_number() == pred.num_vertices
    np.testing.assert_allclose(m.vertex_scalar_array(), 2.0, atol=1e-4)  # quality = cm
    want = heatmap_colors(np.array([0.02]), 0.05)[0]
    got = np.rint(m.vertex_color_matrix()[:, :3] * 255)
    np.testing.assert_array_equal(got, np.tile(want, (len(got), 1)))
    assert heatmap_colors(np.array([0.0]), 0.05)[0].tolist() != want.tolist()


def test_read_mesh_errors(tmp_path):
    with pytest.raises(DataError, match="no such"):
        read_mesh(tmp_path / "none.ply")
    txt = tmp_path / "notes.ply"
    txt.write_text("hello\n")
    with pytest.raises(DataError, match="not a PLY"):
        read_mesh(txt)
    pts = MeshData(np.zeros((3, 3)), np.zeros((0, 3), np.int64))
    write_mesh_ply(tmp_path / "points.ply", pts)
    with pytest.raises(DataError, match="no triangles"):
        read_mesh(tmp_path / "points.ply")


def test_mesh_ply_round_trip_and_quads(tmp_path):
    from plyfile import PlyData, PlyElement

    m = corner()
    m.colors = np.full((m.num_vertices, 3), 7, np.uint8)
    back = read_mesh(write_mesh_ply(tmp_path / "m.ply", m))
    np.testing.assert_allclose(back.vertices, m.vertices, atol=1e-6)
    np.testing.assert_array_equal(back.faces, m.faces)
    np.testing.assert_array_equal(back.labels, m.labels)
    assert back.class_names == ["floor", "wall"] and (back.colors == 7).all()
    # a quad face is split into two triangles
    v = np.zeros(4, [("x", "f4"), ("y", "f4"), ("z", "f4")])
    v["x"], v["y"] = [0, 1, 1, 0], [0, 0, 1, 1]
    f = np.empty(1, [("vertex_indices", "O")])
    f["vertex_indices"][0] = np.array([0, 1, 2, 3], np.int32)
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face")]).write(
        str(tmp_path / "quad.ply")
    )
    q = read_mesh(tmp_path / "quad.ply")
    np.testing.assert_array_equal(q.faces, [[0, 1, 2], [0, 2, 3]])
    assert q.area() == pytest.approx(1.0)


@pytest.mark.data
def test_office0_mesh_against_itself(replica_office0):
    gt = read_mesh(replica_office0 / "office0_mesh.ply")
    assert gt.num_vertices == 25_149 and gt.num_faces == 50_000
    met, _ = compare_meshes(gt, gt, samples=50_000)
    assert met["accuracy_cm"] < 1e-3 and met["fscore"] == 100.0


def test_synthetic_room_against_itself_per_class():
    """`sgtool synth`'s labelled room against itself: IoU 100 except where two classes'
    surfaces coincide (a lamp's base face lies on the floor: the closest-point label ties)."""
    scene = pytest.importorskip("sgtool.synth.scene")
    room = scene.build_room(seed=0)
    m = MeshData(room.vertices, room.triangles, None, room.vertex_labels, room.class_names)
    met, _ = compare_meshes(m, m, samples=50_000)
    assert met["accuracy_cm"] < 1e-4 and met["fscore"] == 100.0
    present = set(np.unique(room.vertex_labels).tolist())
    assert {v["id"] for v in met["per_class"].values()} == present
    ious = sorted(v["iou"] for v in met["per_class"].values())
    # the lamp's base (a share s of its area) coincides with the floor: which label a tie
    # takes is up to Open3D's closest-point query (it changed between 0.19 and 0.20), so the
    # bound is the worst case, every tie to the floor: IoU = (1 - s) / (1 + s)
    tri = room.vertices[room.triangles]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    lamp = room.tri_labels == scene.CLASS_ID["lamp"]
    share = area[lamp & (tri[:, :, 2].max(1) < 1e-6)].sum() / area[lamp].sum()
    assert 0.05 < share < 0.15
    assert met["per_class"]["lamp"]["iou"] == ious[0]
    assert ious[0] >= 100 * (1 - share) / (1 + share) - 0.5  # sampling noise of 50k samples
    assert ious[2] == 100.0 and met["miou"] > 99
    assert met["label_accuracy"] > 99
