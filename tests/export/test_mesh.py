"""TSDF meshes: exact-depth fusion, meshes of a run (pymeshlab reads them), semantic labels."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from sgtool.eval.reconstruction import compare_meshes
from sgtool.export.from_run import export_mesh
from sgtool.export.mesh import TSDFOptions, fuse_views, label_vertices
from sgtool.export.meshio import read_mesh, to_open3d_tensor
from sgtool.map.gaussian_map import GaussianMap
from sgtool.run_folder import load_run

from .make_run import CLASS_COLORS, FLOOR_RGB, WALL_RGB, corner_gt_mesh, corner_run, corner_scene


def raycast_depth(mesh, camera, c2w: np.ndarray) -> np.ndarray:
    """Exact z-depth [H, W] of ``mesh`` seen from ``c2w`` (0 where no hit)."""
    import open3d as o3d
    import open3d.core as o3c

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(to_open3d_tensor(mesh))
    u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    d = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(u.shape)], -1)
    dw = d @ c2w[:3, :3].T  # z-component 1 in the camera: t_hit is the z-depth
    rays = np.concatenate([np.broadcast_to(c2w[:3, 3], dw.shape), dw], -1).astype(np.float32)
    t = scene.cast_rays(o3c.Tensor(rays))["t_hit"].numpy()
    return np.where(np.isfinite(t), t, 0.0).astype(np.float32)


def test_fusion_of_exact_depth_is_accurate():
    """Exact depth of two slanted planes fuses to < 2 mm mean error (pixel-centre convention:
    without the +0.5 principal-point shift for Open3D this is ~5 mm)."""
    s, gt = corner_scene(), corner_gt_mesh()
    views = [
        (raycast_depth(gt, s.camera, c2w), np.full((120, 160, 3), 0.4, np.float32),
         np.linalg.inv(c2w))
        for c2w in s.c2w
    ]  # fmt: skip
    mesh = fuse_views(views, s.camera, TSDFOptions(voxel_size=0.02))
    m, _ = compare_meshes(mesh, gt, samples=20_000)
    assert m["accuracy_cm"] < 0.2
    np.testing.assert_array_equal(mesh.colors, 102)  # grey 0.4 -> 102 everywhere


@pytest.fixture(scope="module")
def corner_meshes(tmp_path_factory):
    run_dir, scene = corner_run(tmp_path_factory.mktemp("corner") / "run")
    run = load_run(run_dir)
    out = run_dir / "export" / "mesh.ply"
    res = export_mesh(run, out, TSDFOptions(voxel_size=0.02))
    return run, res, out, out.with_name("mesh_semantic.ply")


def _pymeshlab(path: Path):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(path))
    return ms, ms.current_mesh()


def test_run_mesh_in_pymeshlab(corner_meshes):
    run, res, mesh_path, _ = corner_meshes
    mesh = read_mesh(mesh_path)
    _ms, m = _pymeshlab(mesh_path)
    assert m.vertex_number() == mesh.num_vertices == res.counts["vertices"] > 1000
    assert m.face_number() == mesh.num_faces == res.counts["triangles"]
    cols = np.rint(m.vertex_color_matrix()[:, :3] * 255)
    v = m.vertex_matrix()
    floor = (v[:, 2] < 0.03) & (v[:, 1] < 1.8)
    wall = (v[:, 1] > 1.97) & (v[:, 2] > 0.2)
    assert floor.sum() > 500 and wall.sum() > 500
    np.testing.assert_allclose(np.median(cols[floor], 0), np.array(FLOOR_RGB) * 255, atol=6)
    np.testing.assert_allclose(np.median(cols[wall], 0), np.array(WALL_RGB) * 255, atol=6)
    # geometry: the rendered map's surface is within a centimetre of the true planes
    met, _ = compare_meshes(mesh, corner_gt_mesh(), samples=20_000)
    assert met["accuracy_cm"] < 1.0 and met["precision"] > 99


def test_semantic_mesh_in_pymeshlab(corner_meshes):
    _, _, mesh_path, sem_path = corner_meshes
    sem = read_mesh(sem_path)
    plain = read_mesh(mesh_path)
    np.testing.assert_array_equal(sem.vertices, plain.vertices)  # same surface
    assert sem.class_names == ["floor", "wall"]
    _ms, m = _pymeshlab(sem_path)
    assert m.vertex_number() == sem.num_vertices
    np.testing.assert_array_equal(m.vertex_scalar_array(), sem.labels)  # label as quality
    cols = np.rint(m.vertex_color_matrix()[:, :3] * 255).astype(int)
    np.testing.assert_array_equal(cols, np.asarray(CLASS_COLORS)[sem.labels])
    v = sem.vertices
    floor = (v[:, 2] < 0.03) & (v[:, 1] < 1.8)
    wall = (v[:, 1] > 1.97) & (v[:, 2] > 0.2)
    assert (sem.labels[floor] == 0).mean() > 0.99 and (sem.labels[wall] == 1).mean() > 0.99
    legend = json.loads((sem_path.parent / "classes.json").read_text())
    assert legend["names"] == ["floor", "wall"]


def test_label_vertices_picks_densest_gaussian():
    """A big opaque Gaussian beats a nearer small faint one; far from both, nearest wins."""
    gmap = GaussianMap.from_points(
        torch.tensor([[0.0, 0, 0], [0.3, 0, 0]]),
        torch.tensor([0.5, 0.02]),
        torch.zeros(2, 3),
        torch.zeros(2, 1),
        opacity=torch.tensor([0.9, 0.1]),
    )
    verts = np.array([[0.25, 0, 0], [0.3, 0, 0], [-1.0, 0, 0]])
    # at 0.25: big one has 0.9 exp(-0.125) = 0.79, small one 0.1 exp(-3.1) = 0.0045
    # at 0.30: big 0.9 exp(-0.18) = 0.75 vs small 0.1: big still wins
    np.testing.assert_array_equal(label_vertices(verts, gmap, np.array([7, 8])), [7, 7, 7])
    gmap.params["opacity_logits"] = torch.logit(torch.tensor([0.05, 0.99]))
    # small one now opaque: at its centre 0.99 > 0.05 exp(-0.18)
    np.testing.assert_array_equal(label_vertices(verts, gmap, np.array([7, 8])), [7, 8, 7])


def test_empty_map_and_bad_options(tmp_path):
    from sgtool.errors import ConfigError, DataError
    from sgtool.export.mesh import mesh_from_map

    s = corner_scene()
    with pytest.raises(DataError, match="no Gaussians"):
        mesh_from_map(GaussianMap.empty(), s.camera, s.c2w)
    with pytest.raises(ConfigError, match="voxel-size"):
        TSDFOptions(voxel_size=0).check()
    with pytest.raises(ConfigError, match="trunc"):
        TSDFOptions(voxel_size=0.02, trunc=0.01).check()
    # every Gaussian behind the cameras: nothing rendered, empty-mesh error, nothing written
    far = GaussianMap.from_points(
        torch.tensor([[1.0, -5.0, 1.0]]), torch.tensor([0.1]), torch.ones(1, 3), torch.zeros(1, 1)
    )
    with pytest.raises(DataError, match="empty mesh"):
        mesh_from_map(far, s.camera, s.c2w)


@pytest.mark.data
def test_replica_office0_gt_depth_fusion(replica_office0):
    """Fusing the four GT depth frames gives a mesh within 2 cm of office0_mesh.ply."""
    frames, camera = _office0_frames(replica_office0)
    views = [(f[0], f[1], np.linalg.inv(f[2])) for f in frames]
    mesh = fuse_views(views, camera, TSDFOptions(voxel_size=0.02))
    gt = read_mesh(replica_office0 / "office0_mesh.ply")
    m, _ = compare_meshes(mesh, gt, samples=50_000)
    assert mesh.num_faces > 10_000
    assert m["accuracy_cm"] < 2.0
    assert m["precision"] > 95


def _office0_frames(root: Path):
    """[(depth_m, rgb, c2w)] of the four frames, via sgtool.data (else read with cv2)."""
    try:
        from sgtool.data import open_sequence

        seq = open_sequence(root, format="replica")
        return [(f.depth_m, f.rgb, f.c2w) for f in seq], seq.camera
    except Exception:  # noqa: BLE001 - loader not available: read the files directly
        import cv2

        from sgtool.geometry.camera import Camera

        cam = json.loads((root / "cam_params.json").read_text())["camera"]
        camera = Camera(cam["w"], cam["h"], cam["fx"], cam["fy"], cam["cx"], cam["cy"])
        traj = np.loadtxt(root / "office0" / "traj.txt").reshape(-1, 4, 4)
        out = []
        for i in range(4):
            res = root / "office0" / "results"
            d = cv2.imread(str(res / f"depth{i:06d}.png"), cv2.IMREAD_UNCHANGED) / cam["scale"]
            c = cv2.cvtColor(cv2.imread(str(res / f"frame{i:06d}.jpg")), cv2.COLOR_BGR2RGB)
            out.append((d.astype(np.float32), (c / 255.0).astype(np.float32), traj[i]))
        return out, camera
