"""Objects and queries on a run built directly from a known room (tests/objects/make_room.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from sgtool.cli import app
from sgtool.objects.boxes import aabb_iou
from sgtool.objects.from_run import objects_from_run
from sgtool.run_folder import load_run

from .make_room import room_run


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    base = tmp_path_factory.mktemp("room")
    return room_run(base / "run", with_gt=base / "scene")


def _invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def _main(monkeypatch, capsys, *args) -> tuple[int, str]:
    """The console-script entry point in-process: (exit code, stderr)."""
    import sys

    from sgtool.cli import main

    monkeypatch.setattr(sys, "argv", ["sgtool", *map(str, args)])
    with pytest.raises(SystemExit) as exc:
        main()
    return exc.value.code, capsys.readouterr().err


def test_instances_of_the_room(room):
    objs = objects_from_run(load_run(room.run_dir))
    assert sorted(o.class_name for o in objs) == ["chair", "chair", "table"]  # no wall / floor
    for g in room.gt:
        o = max(objs, key=lambda o: (o.class_id == g.class_id) * aabb_iou(o.aabb, g.aabb))
        assert aabb_iou(o.aabb, g.aabb) > 0.75
        assert np.linalg.norm(o.centroid - g.centroid) < 0.03
        assert o.confidence == pytest.approx(np.exp(10) / (np.exp(10) + 4), rel=1e-4)
        assert o.obb.extent == pytest.approx(np.sort(o.obb.extent)[::-1][[0, 1, 2]], abs=0.5)
    assert sum(o.num_gaussians for o in objs) == sum(len(o.members) for o in objs)


def test_rendered_views_give_depth_and_the_class_of_what_is_seen(room):
    """The renders behind the surface step and the gap test: the first camera looks at the
    wall x = 3 over the floor; rendered labels agree with the mesh's class at the pixel."""
    from sgtool.objects.views import render_views

    run = load_run(room.run_dir)
    views = render_views(run, max_views=4)
    assert len(views) == 4 and views.depth.shape == (4, run.camera.height, run.camera.width)
    np.testing.assert_array_equal(views.frames, np.arange(4))
    seen = views.depth > 0
    assert seen.mean() > 0.9
    assert np.all((views.labels >= 0) == seen)
    # ray-cast the GT mesh at the first view: where it hits, the rendered class mostly agrees
    import open3d as o3d
    import open3d.core as o3c

    from sgtool.export.meshio import to_open3d_tensor

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(to_open3d_tensor(room.mesh))
    cam, c2w = run.camera, views.c2w[0]
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    d = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(u.shape)], -1)
    d = d.reshape(-1, 3) @ c2w[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rays = np.concatenate([np.broadcast_to(c2w[:3, 3], d.shape), d], 1).astype(np.float32)
    prim = scene.cast_rays(o3c.Tensor(rays))["primitive_ids"].numpy().astype(np.int64)
    hit = prim < len(room.mesh.faces)
    gt_lab = np.full(len(prim), -1)
    gt_lab[hit] = room.mesh.labels[room.mesh.faces[prim[hit], 0]]
    both = hit & seen[0].reshape(-1)
    assert both.mean() > 0.8
    agree = np.mean(views.labels[0].reshape(-1)[both] == gt_lab[both])
    assert agree > 0.9


def test_objects_cli_writes_json_and_plys_and_scores(room, tmp_path):
    from plyfile import PlyData

    res = _invoke("objects", room.run_dir)
    assert res.exit_code == 0, res.output
    doc = json.loads((room.run_dir / "objects.json").read_text())
    assert doc["format"] == "sgtool objects" and len(doc["objects"]) == 3
    o = doc["objects"][0]
    assert set(o) == {
        "id",
        "class",
        "class_name",
        "centroid",
        "aabb",
        "obb",
        "num_gaussians",
        "confidence",
    }
    assert set(o["aabb"]) == {"min", "max"} and set(o["obb"]) == {"centre", "extent", "rotation"}
    plys = sorted((room.run_dir / "objects").glob("*.ply"))
    assert len(plys) == 3
    v = PlyData.read(str(plys[0]))["vertex"]
    assert len(v) == doc["objects"][0]["num_gaussians"] and "red" in v.data.dtype.names
    assert "chair" in res.output
    res = _invoke(
        "objects", room.run_dir, "--gt", room.run_dir.parent / "scene/objects.json", "--json"
    )
    assert res.exit_code == 0, res.output
    score = json.loads(res.output.strip().splitlines()[-1])
    assert score["precision"] == 1.0 and score["recall"] == 1.0 and score["seen"] == 3
    assert score["centroid_error_cm_median"] < 3 and score["box_iou_median"] > 0.75


def test_query_nearest_first_and_unknown_class(room, monkeypatch, capsys):
    assert _invoke("objects", room.run_dir).exit_code == 0
    res = _invoke("query", room.run_dir, "--class", "chair", "--near", "2.5,0.5,0", "--json")
    assert res.exit_code == 0, res.output
    hits = json.loads(res.output)
    assert [round(h["centroid"][0], 1) for h in hits] == [2.2, 0.7]
    assert hits[0]["distance_m"] < hits[1]["distance_m"]
    res = _invoke(
        "query", room.run_dir, "--class", "CHAIR", "--near", "2.5,0.5,0", "--radius", "1", "--json"
    )
    assert len(json.loads(res.output)) == 1
    # issue 31: no hits read "no chair instances of the last camera position"
    res = _invoke("query", room.run_dir, "--class", "chair", "--near", "9,9,0", "--radius", "0.5")
    assert res.exit_code == 0, res.output
    assert res.output.strip() == (
        "no chair instances within 0.5 m of the given point (9.00, 9.00, 0.00)"
    )
    res = _invoke("query", room.run_dir, "--class", "floor")
    assert res.exit_code == 0, res.output
    assert res.output.strip() == f"no floor instances in {room.run_dir / 'objects.json'}"
    code, err = _main(monkeypatch, capsys, "query", room.run_dir, "--class", "chiar")
    assert code == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1
    assert "did you mean chair" in err and "table" in err
    code, err = _main(
        monkeypatch, capsys, "query", room.run_dir, "--class", "chair", "--near", "1,2"
    )
    assert code == 2 and "--near" in err


def test_run_without_semantics_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    run = room_run(tmp_path / "plain", semantic=False).run_dir
    code, err = _main(monkeypatch, capsys, "objects", run)
    assert code == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1
    assert "--semantics" in err
    assert not (run / "objects.json").exists()
