"""`sgtool floorplan` on the built room of tests/objects/make_room.py."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from sgtool.cli import app
from sgtool.floorplan.rosmap import CODE_FREE, CODE_OCCUPIED, CODE_UNKNOWN, read_ros_map

from ..objects.make_room import ROOM, room_run


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    base = tmp_path_factory.mktemp("fp")
    return room_run(base / "run", with_gt=base / "scene")


def _cell(m, x, y):
    i = int(np.floor((x - m.origin[0]) / m.resolution))
    j = int(np.floor((y - m.origin[1]) / m.resolution))
    return m.codes[m.codes.shape[0] - 1 - j, i]


def test_floorplan_files_layers_and_score(room):
    gt = room.run_dir.parent / "scene" / "mesh.ply"
    args = ["floorplan", str(room.run_dir), "--resolution", "0.05", "--gt", str(gt), "--json"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    score = json.loads(res.output.strip().splitlines()[-1])
    assert set(score) == {"occupancy_iou", "cells", "resolution_m"}
    assert score["occupancy_iou"] > 0.9 and score["resolution_m"] == 0.05
    # the walls alone: 4 walls of 3 m at 5 cm, so at least 240 occupied cells
    assert score["cells"] > 4 * ROOM[0] / 0.05
    folder = room.run_dir / "floorplan"
    m = read_ros_map(folder / "map.yaml")
    assert m.resolution == pytest.approx(0.05)
    # walls and furniture occupied, the open middle free, beyond the walls unknown
    assert _cell(m, 0.01, 1.5) == CODE_OCCUPIED and _cell(m, 2.99, 1.5) == CODE_OCCUPIED
    assert _cell(m, 0.7, 0.7) == CODE_OCCUPIED and _cell(m, 1.5, 2.1) == CODE_OCCUPIED
    assert _cell(m, 1.5, 1.3) == CODE_FREE and _cell(m, 1.2, 0.9) == CODE_FREE
    assert _cell(m, -0.06, 1.5) == CODE_UNKNOWN and _cell(m, 1.5, 3.07) == CODE_UNKNOWN
    sem = np.load(folder / "semantic.npy")
    assert sem.shape == m.codes.shape and sem.dtype == np.int64
    assert np.all(sem[m.codes == CODE_UNKNOWN] == -1)
    rows, cols = np.nonzero(m.codes == CODE_OCCUPIED)
    assert set(np.unique(sem[rows, cols])) == {1, 3, 4}  # wall, chair, table
    assert (sem[m.codes == CODE_FREE] == 0).mean() > 0.95  # floor (wall bases aside)
    assert (folder / "semantic.png").read_bytes().startswith(b"\x89PNG")
    meta = json.loads((folder / "floorplan.json").read_text())
    assert meta["floor_z_m"] == pytest.approx(0.0, abs=0.01)
    assert meta["origin"] == pytest.approx(list(m.origin[:2]))


def test_height_band_without_gaussians_is_a_one_line_error(room, monkeypatch, capsys):
    from sgtool.cli import main

    before = sorted(p.name for p in room.run_dir.iterdir())
    monkeypatch.setattr(
        sys, "argv", ["sgtool", "floorplan", str(room.run_dir), "--height-band", "2.5,3.0"]
    )
    with pytest.raises(SystemExit) as exc:
        main()
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.startswith("error: ") and "no Gaussians" in err
    assert len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in room.run_dir.iterdir()) == before
    monkeypatch.setattr(
        sys, "argv", ["sgtool", "floorplan", str(room.run_dir), "--height-band", "1"]
    )
    with pytest.raises(SystemExit) as exc:
        main()
    assert exc.value.code == 2 and "--height-band" in capsys.readouterr().err


def _floorplan_json(run_dir, gt):
    res = CliRunner().invoke(app, ["floorplan", str(run_dir), "--gt", str(gt), "--json"])
    assert res.exit_code == 0, res.output
    meta = json.loads((run_dir / "floorplan" / "floorplan.json").read_text())
    return json.loads(res.output.strip().splitlines()[-1]), meta


def test_floorplan_without_semantics_is_geometry_only(tmp_path):
    """Issue 31: without a classifier every point counted as floor (floor_id = -1 is also
    "no label"): 0 occupied cells. The floor is now the dominant horizontal plane."""
    room = room_run(tmp_path / "run", semantic=False, with_gt=tmp_path / "scene")
    score, meta = _floorplan_json(room.run_dir, tmp_path / "scene" / "mesh.ply")
    assert score["occupancy_iou"] > 0.85 and score["cells"] > 4 * ROOM[0] / 0.05
    assert meta["floor_from"] == "plane" and meta["world_to_plan"] is None
    assert meta["floor_z_m"] == pytest.approx(0.0, abs=0.01)
    assert meta["counts"]["occupied"] > 4 * ROOM[0] / 0.05
    m = read_ros_map(room.run_dir / "floorplan" / "map.yaml")
    assert _cell(m, 0.01, 1.5) == CODE_OCCUPIED and _cell(m, 2.99, 1.5) == CODE_OCCUPIED
    assert _cell(m, 0.7, 0.7) == CODE_OCCUPIED and _cell(m, 1.5, 2.1) == CODE_OCCUPIED
    assert _cell(m, 1.5, 1.3) == CODE_FREE and _cell(m, 1.2, 0.9) == CODE_FREE
    assert not (room.run_dir / "floorplan" / "semantic.npy").exists()


def test_floorplan_levels_a_world_that_is_not_z_up(tmp_path):
    """A SUN3D-like world (y down, tilted 8 degrees): the floor plane is found and levelled."""
    from scipy.spatial.transform import Rotation

    world = np.eye(4)
    world[:3, :3] = Rotation.from_euler("xz", [98.0, 20.0], degrees=True).as_matrix()
    world[:3, 3] = (0.3, -1.0, 2.0)
    room = room_run(tmp_path / "run", semantic=False, with_gt=tmp_path / "scene", world=world)
    score, meta = _floorplan_json(room.run_dir, tmp_path / "scene" / "mesh.ply")
    assert meta["floor_from"] == "plane"
    rot = np.asarray(meta["world_to_plan"])
    up = world[:3, :3] @ np.array([0.0, 0.0, 1.0])  # the room's up in this world
    np.testing.assert_allclose(rot @ up, [0.0, 0.0, 1.0], atol=0.01)
    assert score["occupancy_iou"] > 0.8 and score["cells"] > 4 * ROOM[0] / 0.05
    assert meta["counts"]["occupied"] > 4 * ROOM[0] / 0.05
