"""Gaussian PLY: the 3DGS layout, read by plyfile and Open3D, lossless round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement

from sgtool.errors import DataError
from sgtool.export.ply import BASE_PROPERTIES, SH_C0, read_gaussian_ply, write_gaussian_ply
from sgtool.map.gaussian_map import GaussianMap


def random_map(n: int = 500, f: int = 16, seed: int = 0) -> GaussianMap:
    g = torch.Generator().manual_seed(seed)
    return GaussianMap(
        {
            "means": torch.randn(n, 3, generator=g) * 3,
            "log_radii": torch.randn(n, generator=g) - 4,
            # colours are not squashed: values outside [0, 1] must survive too
            "rgb": torch.rand(n, 3, generator=g) * 1.4 - 0.2,
            "opacity_logits": torch.randn(n, generator=g) * 3,
            "embeddings": torch.randn(n, f, generator=g),
        }
    )


@pytest.fixture
def written(tmp_path):
    gmap = random_map()
    labels = np.arange(len(gmap)) % 3
    path = write_gaussian_ply(
        tmp_path / "g.ply", gmap, labels, ["floor", "wall", "chair"], [(1, 2, 3), (4, 5, 6)]
    )
    return path, gmap, labels


def test_layout_and_values_with_plyfile(written):
    path, gmap, labels = written
    ply = PlyData.read(str(path))
    assert not ply.text and ply.byte_order == "<"
    assert [e.name for e in ply.elements] == ["vertex"]
    v = ply["vertex"]
    names = [p.name for p in v.properties]
    sem = [f"sem_{i}" for i in range(16)]
    assert names == list(BASE_PROPERTIES) + sem + ["label", "rgb_0", "rgb_1", "rgb_2"]
    assert all(not hasattr(p, "len_dtype") for p in v.properties)  # no list properties
    assert v["label"].dtype.kind == "i" and v["x"].dtype == np.float32
    d = v.data
    sd = gmap.state_dict()
    np.testing.assert_array_equal(np.stack([d["x"], d["y"], d["z"]], 1), sd["means"].numpy())
    f_dc = np.stack([d[f"f_dc_{i}"] for i in range(3)], 1)
    np.testing.assert_allclose(f_dc, (sd["rgb"].numpy() - 0.5) / SH_C0, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(d["opacity"], sd["opacity_logits"].numpy())
    for i in range(3):
        np.testing.assert_array_equal(d[f"scale_{i}"], sd["log_radii"].numpy())
        np.testing.assert_array_equal(d[["nx", "ny", "nz"][i]], 0)
    np.testing.assert_array_equal(d["rot_0"], 1)
    for k in ("rot_1", "rot_2", "rot_3"):
        np.testing.assert_array_equal(d[k], 0)
    np.testing.assert_array_equal(np.stack([d[k] for k in sem], 1), sd["embeddings"].numpy())
    np.testing.assert_array_equal(d["label"], labels)
    assert any('["floor", "wall", "chair"]' in c for c in ply.comments)
    legend = json.loads((path.parent / "classes.json").read_text())
    assert legend["names"] == ["floor", "wall", "chair"]
    assert legend["colors"][:2] == [[1, 2, 3], [4, 5, 6]] and len(legend["colors"]) == 3


def test_open3d_reads_every_property(written):
    import open3d as o3d

    path, gmap, labels = written
    pc = o3d.t.io.read_point_cloud(str(path))
    sd = gmap.state_dict()
    np.testing.assert_array_equal(pc.point.positions.numpy(), sd["means"].numpy())
    np.testing.assert_allclose(
        pc.point["f_dc"].numpy(), (sd["rgb"].numpy() - 0.5) / SH_C0, rtol=1e-6, atol=1e-6
    )
    np.testing.assert_array_equal(pc.point["opacity"].numpy()[:, 0], sd["opacity_logits"])
    # Open3D's 3DGS reader turns the stored log-scales into linear scales (= radii)
    np.testing.assert_allclose(
        pc.point["scale"].numpy(), sd["log_radii"].exp()[:, None].repeat(1, 3), rtol=1e-6
    )
    np.testing.assert_array_equal(pc.point["rot"].numpy(), np.tile([1, 0, 0, 0], (len(gmap), 1)))
    for i in range(16):
        np.testing.assert_array_equal(pc.point[f"sem_{i}"].numpy()[:, 0], sd["embeddings"][:, i])
    np.testing.assert_array_equal(pc.point["label"].numpy()[:, 0], labels)


def test_round_trip_is_lossless(written):
    path, gmap, labels = written
    back = read_gaussian_ply(path)
    for k, v in gmap.state_dict().items():
        if k == "anchors":  # loop-closure bookkeeping, not a Gaussian property in the PLY
            continue
        assert torch.equal(back.map.params[k], v), k
    np.testing.assert_array_equal(back.labels, labels)
    assert back.class_names == ["floor", "wall", "chair"]


def test_no_labels_and_no_features(tmp_path):
    gmap = random_map(n=10, f=0)
    back = read_gaussian_ply(write_gaussian_ply(tmp_path / "g.ply", gmap))
    assert back.map.num_features == 0 and (back.labels == -1).all() and back.class_names is None
    assert torch.equal(back.map.means, gmap.means)


def test_foreign_3dgs_file_colour_from_f_dc(tmp_path):
    """A 3DGS PLY from another tool (anisotropic scales, no rgb_*) is read approximately."""
    n = 4
    dt = [(k, "<f4") for k in BASE_PROPERTIES]
    v = np.zeros(n, dt)
    v["f_dc_0"] = (np.array([0.0, 0.25, 0.5, 1.0]) - 0.5) / SH_C0
    v["scale_0"], v["scale_1"], v["scale_2"] = np.log(0.01), np.log(0.02), np.log(0.04)
    v["opacity"] = 2.0
    path = tmp_path / "other.ply"
    PlyData([PlyElement.describe(v, "vertex")]).write(str(path))
    back = read_gaussian_ply(path)
    np.testing.assert_allclose(back.map.rgb[:, 0].numpy(), [0.0, 0.25, 0.5, 1.0], atol=1e-6)
    np.testing.assert_allclose(back.map.radii.numpy(), 0.02, rtol=1e-5)  # geometric mean
    np.testing.assert_allclose(back.map.opacity.numpy(), 1 / (1 + np.exp(-2.0)), rtol=1e-6)
    assert (back.labels == -1).all()


def test_bad_files(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        read_gaussian_ply(tmp_path / "missing.ply")
    junk = tmp_path / "junk.ply"
    junk.write_text("not a ply at all\n")
    with pytest.raises(DataError, match="not a Gaussian PLY"):
        read_gaussian_ply(junk)
    pts = tmp_path / "points.ply"
    PlyData(
        [PlyElement.describe(np.zeros(3, [("x", "f4"), ("y", "f4"), ("z", "f4")]), "vertex")]
    ).write(str(pts))
    with pytest.raises(DataError, match="not a 3DGS"):
        read_gaussian_ply(pts)
