"""What the viewer draws, without a server: splat arrays, colours, groups, poses, objects."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from sgtool.errors import RunFolderError
from sgtool.geometry.se3 import quaternion_to_matrix
from sgtool.run_folder import load_run
from sgtool.viewer.objects import load_objects
from sgtool.viewer.scene import (
    c2w_to_wxyz_position,
    frames_to_draw,
    gt_in_map_frame,
    scene_from_arrays,
    scene_from_run,
)

from ..export.make_run import CLASS_COLORS, FLOOR_RGB, WALL_RGB, corner_run, look_at

OBJECTS = [
    {
        "id": 3,
        "class": 1,
        "class_name": "wall",
        "centroid": [1.0, 2.0, 0.75],
        "aabb": {"min": [0.0, 1.95, 0.0], "max": [2.0, 2.05, 1.5]},
        "obb": {
            "centre": [1.0, 2.0, 0.75],
            "extent": [2.0, 0.1, 1.5],
            "rotation": [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
        },
        "num_gaussians": 7500,
        "confidence": 0.9,
    },
    {"id": 4, "class": 0, "aabb": {"min": [0.0, 0.0, -0.01], "max": [2.0, 2.0, 0.01]}},
]


@pytest.fixture(scope="module")
def corner(tmp_path_factory):
    run_dir, s = corner_run(tmp_path_factory.mktemp("view") / "run")
    return run_dir, s


def test_scene_of_a_run_has_the_map_classes_and_trajectories(corner):
    run_dir, s = corner
    sc = scene_from_run(load_run(run_dir))
    n = len(s.gmap)
    assert len(sc) == n and sc.centres.shape == (n, 3) and sc.centres.dtype == np.float32
    np.testing.assert_allclose(sc.centres, s.gmap.means.numpy())
    np.testing.assert_allclose(sc.opacity, 0.95, atol=1e-6)
    cov = sc.covariances()
    assert cov.shape == (n, 3, 3)
    np.testing.assert_allclose(cov[:, 0, 0], 0.01**2, rtol=1e-5)  # radius 0.5 x 0.02 m
    np.testing.assert_allclose(cov[:, 0, 1], 0.0)
    assert sc.class_names == ["floor", "wall"] and sc.has_semantics
    groups = sc.groups()
    assert sorted(groups) == [0, 1]
    assert len(groups[0]) == int((s.labels == 0).sum()) == 10000
    assert len(groups[1]) == int((s.labels == 1).sum()) == 7500
    # rgb mode: the map's colours; semantic mode: the run's class colours
    rgb = sc.colors("rgb", groups[0][:5])
    np.testing.assert_allclose(rgb, np.tile(FLOOR_RGB, (5, 1)), atol=1e-6)
    np.testing.assert_allclose(sc.colors("rgb", groups[1][:1])[0], WALL_RGB, atol=1e-6)
    sem = sc.colors("semantic")
    np.testing.assert_allclose(sem[groups[0][0]], np.array(CLASS_COLORS[0]) / 255.0)
    np.testing.assert_allclose(sem[groups[1][0]], np.array(CLASS_COLORS[1]) / 255.0)
    with pytest.raises(ValueError, match="colour mode"):
        sc.colors("depth")
    # estimated + ground truth (equal here), keyframes, frustum shape from the camera
    assert [t.name for t in sc.trajectories] == ["estimated", "ground truth"]
    np.testing.assert_allclose(sc.trajectories[1].c2w, s.c2w, atol=1e-6)
    assert sc.trajectories[0].keyframes == [0, 1, 2]
    assert sc.aspect == pytest.approx(160 / 120)
    assert sc.fov_y == pytest.approx(2 * np.arctan(60 / 125.0))
    # cameras look down at the corner with z up: "up" is close to +z
    assert sc.up_direction()[2] > 0.8
    assert sc.objects == []


def test_scene_without_semantics_is_one_group_and_rgb_only(tmp_path):
    run_dir, s = corner_run(tmp_path / "run", semantic=False)
    sc = scene_from_run(load_run(run_dir))
    assert not sc.has_semantics and list(sc.groups()) == [-1]
    np.testing.assert_allclose(sc.colors("semantic"), sc.colors("rgb"))


def test_labels_beyond_the_names_get_names_and_palette_colours():
    sc = scene_from_arrays(
        np.zeros((3, 3)), np.full(3, 0.1), np.full((3, 3), 2.0), np.ones(3),
        labels=np.array([0, 2, -1]), class_names=["a"],
    )  # fmt: skip
    assert sc.class_names == ["a", "class_1", "class_2"]
    assert sorted(sc.groups()) == [-1, 0, 2]
    np.testing.assert_allclose(sc.colors("rgb"), 1.0)  # clipped to [0, 1]
    np.testing.assert_allclose(sc.colors("semantic")[2], np.array([128, 128, 128]) / 255)


def test_pose_to_quaternion_round_trip():
    rng = np.random.default_rng(0)
    poses = [look_at((1.0, -0.6, 1.2), (1.0, 1.4, 0.3)), np.diag([1.0, -1.0, -1.0, 1.0])]
    for _ in range(20):
        q = rng.normal(size=4)
        p = np.eye(4)
        p[:3, :3] = quaternion_to_matrix(torch.tensor(q / np.linalg.norm(q))).numpy()
        p[:3, 3] = rng.normal(size=3)
        poses.append(p)
    for p in poses:
        wxyz, pos = c2w_to_wxyz_position(p)
        assert wxyz[0] >= 0 and np.linalg.norm(wxyz) == pytest.approx(1.0)
        back = quaternion_to_matrix(torch.tensor(wxyz)).numpy()
        np.testing.assert_allclose(back, p[:3, :3], atol=1e-9)
        np.testing.assert_allclose(pos, p[:3, 3])


def test_ground_truth_is_drawn_from_the_first_estimated_pose():
    est = np.stack([np.eye(4), np.eye(4)])
    est[1, :3, 3] = [0.1, 0.0, 0.0]
    gt = np.stack([np.eye(4), np.eye(4)])
    gt[:, :3, 3] = [[5.0, 1.0, 0.0], [5.0, 1.2, 0.0]]  # a world 5 m away, moving along y
    out = gt_in_map_frame(est, gt)
    np.testing.assert_allclose(out[0], est[0], atol=1e-12)
    np.testing.assert_allclose(out[1, :3, 3], [0.0, 0.2, 0.0], atol=1e-12)


def test_frames_to_draw_keeps_keyframes_and_the_last_frame():
    assert frames_to_draw(0, [], 10) == []
    assert frames_to_draw(5, [0, 2], 60) == [0, 1, 2, 3, 4]
    sel = frames_to_draw(1000, list(range(0, 1000, 8)), 60)
    assert len(sel) <= 62 and sel[-1] == 999 and sel[0] == 0
    sel = frames_to_draw(1000, [0, 100, 500], 10)
    assert {0, 100, 500, 999} <= set(sel) and len(sel) <= 11


def test_objects_json_list_and_dict_forms(tmp_path):
    p = tmp_path / "objects.json"
    p.write_text(json.dumps({"objects": OBJECTS}))
    obs = load_objects(p)
    assert [o.id for o in obs] == [3, 4]
    a, b = obs
    assert a.class_id == 1 and a.class_name == "wall" and a.confidence == 0.9
    assert a.num_gaussians == 7500
    np.testing.assert_allclose(a.extent, [2.0, 0.1, 1.5])
    np.testing.assert_allclose(a.rotation @ a.rotation.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(a.rotation[:, 0], [0.0, 1.0, 0.0], atol=1e-12)
    # the second has only an aabb: centre and extent from min / max, axis-aligned
    np.testing.assert_allclose(b.centre, [1.0, 1.0, 0.0])
    np.testing.assert_allclose(b.extent, [2.0, 2.0, 0.02])
    np.testing.assert_allclose(b.rotation, np.eye(3))
    assert b.class_name == "class_0"
    p.write_text(json.dumps(OBJECTS))  # a top-level list
    assert [o.id for o in load_objects(p)] == [3, 4]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("{not json", "not readable JSON"),
        ('{"things": []}', "expected a list of objects"),
        ('[{"id": 1}]', "neither an obb nor an aabb"),
        ('[{"id": 1, "aabb": {"min": [0, 0], "max": [1, 1, 1]}}]', "aabb.min must be 3 numbers"),
        ("[3]", "object 0 is not a JSON object"),
    ],
)
def test_bad_objects_json_names_the_file(tmp_path, text, message):
    p = tmp_path / "objects.json"
    p.write_text(text)
    with pytest.raises(RunFolderError, match=message) as exc:
        load_objects(p)
    assert str(p) in str(exc.value)


def test_run_objects_json_is_picked_up(tmp_path):
    run_dir, _ = corner_run(tmp_path / "run")
    (run_dir / "objects.json").write_text(json.dumps(OBJECTS))
    sc = scene_from_run(load_run(run_dir))
    assert [o.id for o in sc.objects] == [3, 4]
