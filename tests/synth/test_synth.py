"""The synthetic room: geometry/label consistency, determinism, trajectory, file formats."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sgtool.data import open_sequence
from sgtool.errors import ConfigError
from sgtool.synth import CLASSES, SynthConfig, build_room, orbit_trajectory, write_scene


def _read_mesh(path):
    import plyfile

    ply = plyfile.PlyData.read(str(path))
    v = ply["vertex"].data
    faces = np.stack(ply["face"].data["vertex_indices"]).astype(np.int64)
    verts = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float32)
    colors = np.stack([v["red"], v["green"], v["blue"]], 1)
    return verts, faces, colors, np.asarray(v["label"]).astype(np.int64)


def _backproject(f, cam):
    v, u = np.nonzero((f.depth_m > 0) & (f.labels >= 0))
    z = f.depth_m[v, u].astype(np.float64)
    pc = np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z], 1)
    return pc @ f.c2w[:3, :3].T + f.c2w[:3, 3], f.labels[v, u]


def test_labelled_pixels_land_on_faces_of_their_class(synth_scene):
    import open3d as o3d

    seq = open_sequence(synth_scene)
    verts, faces, _, vlabels = _read_mesh(seq.mesh_path)
    face_label = vlabels[faces[:, 0]]
    assert (vlabels[faces] == face_label[:, None]).all()  # faces never mix classes
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(faces.astype(np.uint32)))
    for i in (0, 15, 29):
        pts, labels = _backproject(seq[i], seq.camera)
        ans = scene.compute_closest_points(o3d.core.Tensor(pts.astype(np.float32)))
        hit = face_label[ans["primitive_ids"].numpy().astype(np.int64)]
        dist = np.linalg.norm(ans["points"].numpy() - pts, axis=1)
        assert (hit == labels).mean() >= 0.99
        assert np.median(dist) < 1e-3  # depth quantisation is 0.15 mm


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    cfg = SynthConfig(frames=4, width=96, height=72, seed=5, depth_noise=0.01, novel=1)
    a = write_scene(tmp_path / "a", cfg)
    b = write_scene(tmp_path / "b", cfg)
    c = write_scene(tmp_path / "c", SynthConfig(frames=4, width=96, height=72, seed=6))
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    # frames, top files (cam_params, classes, mesh, objects, synth, traj), novel
    assert files_a == files_b and len(files_a) == 4 * 3 + 6 + 3 + 3
    for rel in files_a:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (a / "mesh.ply").read_bytes() != (c / "mesh.ply").read_bytes()
    assert (a / "traj.txt").read_text() != (c / "traj.txt").read_text()


def test_depth_noise_has_the_requested_std(tmp_path):
    clean = open_sequence(write_scene(tmp_path / "clean", SynthConfig(frames=1, seed=2)))[0]
    noisy = open_sequence(
        write_scene(tmp_path / "noisy", SynthConfig(frames=1, seed=2, depth_noise=0.02))
    )[0]
    diff = (noisy.depth_m - clean.depth_m)[clean.depth_m > 0]
    assert diff.std() == pytest.approx(0.02, rel=0.05)
    assert abs(diff.mean()) < 1e-3
    np.testing.assert_array_equal(noisy.rgb, clean.rgb)


def test_scene_content_and_files(synth_scene):
    seq = open_sequence(synth_scene)
    assert seq.format_name == "replica" and len(seq) == 30
    assert seq.has_poses and seq.has_labels and seq.mesh_path.name == "mesh.ply"
    assert len(seq.class_names) >= 8 and seq.class_names == [n for n, _ in CLASSES]
    cls = json.loads((synth_scene / "classes.json").read_text())
    assert cls["ignore_value"] == 255 and len(cls["classes"]) == len(CLASSES)
    cam = json.loads((synth_scene / "cam_params.json").read_text())["camera"]
    assert set(cam) == {"w", "h", "fx", "fy", "cx", "cy", "scale"} and cam["scale"] == 6553.5
    room = build_room(3)
    furniture = set(np.unique(room.tri_labels)) - {0, 1, 2}
    assert len(furniture) >= 6
    seen = set()
    depths = []
    for i in range(0, 30, 3):
        f = seq[i]
        seen |= set(np.unique(f.labels).tolist())
        depths.append(f.depth_m[f.depth_m > 0])
        # textured: colour gradients over most of the image
        g = np.abs(np.diff(f.rgb.mean(-1), axis=1))
        assert (g > 1e-3).mean() > 0.5
    d = np.concatenate(depths)
    assert ((d > 0.5) & (d < 5.0)).mean() > 0.98
    assert len(seen) >= 5
    novel = open_sequence(synth_scene / "novel")
    assert len(novel) == 2 and novel.has_poses and novel.has_labels


def test_open3d_reads_the_mesh_with_colours(synth_scene):
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(synth_scene / "mesh.ply"))
    verts, faces, colors, labels = _read_mesh(synth_scene / "mesh.ply")
    assert len(mesh.vertices) == len(verts) and len(mesh.triangles) == len(faces)
    assert mesh.has_vertex_colors()
    np.testing.assert_allclose(np.asarray(mesh.vertex_colors), colors / 255.0, atol=1e-6)
    assert labels.min() >= 0 and labels.max() < len(CLASSES)


def test_trajectory_is_smooth_and_inside_the_room():
    room = build_room(0)
    c2w = orbit_trajectory(room.size, 300, seed=0)
    pos = c2w[:, :3, 3]
    assert (pos > 0.8).all() and (pos < room.size - 0.8).all()
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    rel = np.einsum("nji,njk->nik", c2w[:-1, :3, :3], c2w[1:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert 0.005 < step.mean() < 0.05 and step.max() < 0.06  # metres per frame
    assert 0.5 < ang.mean() < 2.5 and ang.max() < 3.0  # degrees per frame
    for r in c2w[:, :3, :3]:
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-9)
        assert np.linalg.det(r) == pytest.approx(1.0)
    # the first frames of a longer path are the shorter path
    np.testing.assert_allclose(orbit_trajectory(room.size, 10, seed=0), c2w[:10])


def _steps(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame camera-centre steps (metres) and rotation angles (degrees)."""
    step = np.linalg.norm(np.diff(c2w[:, :3, 3], axis=0), axis=1)
    rel = np.einsum("nji,njk->nik", c2w[:-1, :3, :3], c2w[1:, :3, :3])
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return step, np.degrees(np.arccos(cos))


@pytest.mark.parametrize("speed", [0.5, 2.0, 3.0])
def test_speed_scales_the_per_frame_motion(speed):
    room = build_room(3)
    base = orbit_trajectory(room.size, 100, seed=3)
    fast = orbit_trajectory(room.size, 31, seed=3, speed=speed)
    s1, a1 = _steps(base)
    s2, a2 = _steps(fast)
    # same curve sampled at speed x k: over short steps the motion per frame scales ~linearly
    assert s2.mean() == pytest.approx(speed * s1[: int(30 * speed)].mean(), rel=0.05)
    assert a2.mean() == pytest.approx(speed * a1[: int(30 * speed)].mean(), rel=0.05)
    if speed == 2.0:  # frame k of the fast path is frame 2k of the default one
        np.testing.assert_allclose(fast, base[:62:2], atol=1e-12)
    np.testing.assert_array_equal(orbit_trajectory(room.size, 31, seed=3, speed=1.0), base[:31])


def test_shake_adds_seeded_jitter_of_the_given_amplitude():
    room = build_room(1)
    base = orbit_trajectory(room.size, 200, seed=1)
    shaky = orbit_trajectory(room.size, 200, seed=1, shake=0.01)
    again = orbit_trajectory(room.size, 200, seed=1, shake=0.01)
    np.testing.assert_array_equal(shaky, again)  # deterministic per seed
    other = orbit_trajectory(room.size, 200, seed=2, shake=0.01)
    assert not np.allclose(other[:, :3, 3] - orbit_trajectory(room.size, 200, seed=2)[:, :3, 3],
                           shaky[:, :3, 3] - base[:, :3, 3])  # fmt: skip
    off = np.linalg.norm(shaky[:, :3, 3] - base[:, :3, 3], axis=1)
    # |u| for u ~ N(0, I) clipped: mean ~1.6 x the amplitude, never above 2 sqrt(3)
    assert 0.013 < off.mean() < 0.019 and off.max() <= 0.01 * 2 * np.sqrt(3) + 1e-12
    rel = np.einsum("nji,njk->nik", base[:, :3, :3], shaky[:, :3, :3])
    ang = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))  # radians
    assert 0.013 < ang.mean() < 0.019
    for r in shaky[:, :3, :3]:
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-9)
    # the jitter of frame k does not depend on the path length
    np.testing.assert_array_equal(orbit_trajectory(room.size, 10, seed=1, shake=0.01), shaky[:10])


def test_speed_and_shake_are_checked():
    with pytest.raises(ConfigError, match="--speed"):
        SynthConfig(speed=0).check()
    with pytest.raises(ConfigError, match="--shake"):
        SynthConfig(shake=-0.1).check()


def _segment_distance(points, a, b):
    """[N] distance of each point to the nearest segment (a_k, b_k) of a polyline."""
    ab = b - a
    t = np.clip(np.einsum("nkj,kj->nk", points[:, None] - a, ab) / (ab**2).sum(-1), 0, 1)
    closest = a + t[..., None] * ab
    return np.linalg.norm(points[:, None] - closest, axis=-1).min(1)


@pytest.mark.parametrize(
    ("placement", "max_dist_m", "max_turn_deg", "min_median_dist_m"),
    [("near", 0.085, 5.0, 0.0), ("far", 0.31, 16.5, 0.12)],
)
def test_novel_views_placement(placement, max_dist_m, max_turn_deg, min_median_dist_m):
    """near: between path poses, <= 8 cm off and <= ~4.5 degrees turned; far: 0.15-0.3 m off."""
    from sgtool.synth import novel_views

    room = build_room(4)
    path = orbit_trajectory(room.size, 60, seed=4)
    views = novel_views(path, room.size, 40, seed=4, placement=placement)
    assert views.shape == (40, 4, 4)
    np.testing.assert_allclose(views[:, :3, :3] @ views[:, :3, :3].transpose(0, 2, 1),
                               np.tile(np.eye(3), (40, 1, 1)), atol=1e-9)  # fmt: skip
    centres = path[:, :3, 3]
    dist = _segment_distance(views[:, :3, 3], centres[:-1], centres[1:])
    assert dist.max() <= max_dist_m and np.median(dist) >= min_median_dist_m
    # the closest path forward axis is within the turn (yaw + pitch + the path's own roll)
    cos = np.einsum("vi,pi->vp", views[:, :3, 2], path[:, :3, 2]).max(1)
    assert np.rad2deg(np.arccos(np.clip(cos, -1, 1))).max() <= max_turn_deg
    # no novel view is a path pose
    gap = np.linalg.norm(views[:, None, :3, 3] - centres[None], axis=-1).min(1)
    assert gap.min() > 1e-3
    with pytest.raises(ValueError, match="near or far"):
        novel_views(path, room.size, 1, placement="middle")
    with pytest.raises(ConfigError, match="--novel-placement"):
        SynthConfig(novel_placement="middle").check()


def test_path_coverage_tells_seen_from_unseen_views():
    """A path pose is fully seen; the same pose turned to face the opposite wall (which a
    60-frame path, about 80 degrees of yaw, never looks at) is mostly unseen; near views drawn
    with the check are all >= 99.5 % seen, while some drawn without it are not."""
    from sgtool.synth import RoomRenderer, novel_views, synth_camera
    from sgtool.synth.coverage import PathCoverage
    from sgtool.synth.trajectory import look_rotation

    room = build_room(0)
    path = orbit_trajectory(room.size, 60, seed=0)
    cov = PathCoverage(RoomRenderer(room), synth_camera(160, 120), path)
    assert cov.seen_fraction(path[30]) == 1.0
    back = path[30].copy()
    f = back[:3, 2]
    back[:3, :3] = look_rotation(np.arctan2(f[1], f[0]) + np.pi, 0.0)
    assert cov.seen_fraction(back) < 0.2
    free = novel_views(path, room.size, 10, seed=0)
    checked = novel_views(path, room.size, 10, seed=0, seen_fraction=cov.seen_fraction)
    assert min(cov.seen_fraction(c) for c in free) < 0.99  # the leak the check closes
    assert min(cov.seen_fraction(c) for c in checked) >= 0.995
