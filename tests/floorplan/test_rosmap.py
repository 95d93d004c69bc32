"""The ROS map_server files: PGM (P5) + YAML written and read back like map_server does."""

from __future__ import annotations

import numpy as np
import pytest

from sgtool.floorplan.grid import Grid
from sgtool.floorplan.rosmap import (
    CODE_FREE,
    CODE_OCCUPIED,
    CODE_UNKNOWN,
    read_pgm,
    read_ros_map,
    write_ros_map,
)


def test_map_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    codes = rng.choice([CODE_UNKNOWN, CODE_FREE, CODE_OCCUPIED], size=(7, 11)).astype(np.int8)
    pgm, yml = write_ros_map(tmp_path, codes, (-1.25, 3.5), 0.05)
    raw = pgm.read_bytes()
    assert raw.startswith(b"P5\n11 7\n255\n") and len(raw) == len(b"P5\n11 7\n255\n") + 77
    img = read_pgm(pgm)
    assert set(np.unique(img)) <= {0, 205, 254}
    assert np.array_equal(img == 0, codes == CODE_OCCUPIED)
    m = read_ros_map(yml)
    assert m.image == pgm and m.mode == "trinary" and m.negate == 0
    assert m.resolution == pytest.approx(0.05)
    assert m.origin == pytest.approx((-1.25, 3.5, 0.0))
    assert m.occupied_thresh == pytest.approx(0.65) and m.free_thresh == pytest.approx(0.196)
    assert np.array_equal(m.codes, codes)  # 205 reads back as unknown, not free
    text = yml.read_text()
    for key in ("image:", "resolution:", "origin:", "negate:", "occupied_thresh:", "free_thresh:"):
        assert key in text


def test_grid_cells_are_in_image_order_with_origin_at_the_lower_left():
    g = Grid((1.0, 2.0), 0.5, width=4, height=3)
    rows, cols, inside = g.cells(np.array([[1.1, 2.1], [2.9, 3.4], [0.9, 2.1], [3.1, 2.1]]))
    assert inside.tolist() == [True, True, False, False]
    assert (rows[0], cols[0]) == (2, 0)  # lower-left cell is the last image row
    assert (rows[1], cols[1]) == (0, 3)  # upper-right cell is row 0
    x, y = g.cell_centres()
    assert (x[2, 0], y[2, 0]) == pytest.approx((1.25, 2.25))
    assert g.extent() == pytest.approx((1.0, 3.0, 2.0, 3.5))
    around = Grid.around(np.array([[0.0, 0.0], [1.0, 0.5]]), 0.1, margin_cells=1)
    assert around.origin == pytest.approx((-0.15, -0.15))  # the extreme points lie mid-cell
    assert (around.width, around.height) == (13, 8)
    r, c, inside = around.cells(np.array([[0.0, 0.0], [1.0, 0.5]]))
    assert inside.all() and c.tolist() == [1, 11] and r.tolist() == [6, 1]


def test_border_phase_keeps_both_walls_off_the_cell_borders():
    from sgtool.floorplan.grid import border_phase

    rng = np.random.default_rng(0)
    # walls at x = 0 and x = 4.013 (1.3 cm past a 5 cm border), 3 mm noise, plus the floor
    x = np.concatenate([rng.normal(0.0, 0.003, 4000), rng.normal(4.013, 0.003, 4000)])
    xy = np.stack([np.concatenate([x, rng.uniform(0, 4, 2000)]), rng.uniform(0, 3, 10000)], 1)
    phase = border_phase(xy, 0.05)
    g = Grid.around(xy, 0.05, phase=phase)
    for wall in (0.0, 4.013):
        frac = ((wall - g.origin[0]) / 0.05) % 1  # where the wall lies in its cell
        assert 0.2 < frac < 0.8
        r, c, _ = g.cells(np.stack([rng.normal(wall, 0.003, 500), np.full(500, 1.0)], 1))
        assert len(np.unique(c)) == 1  # the noisy wall is one cell thick
    assert g.cells(xy)[2].all()
    plain = Grid.around(xy, 0.05)  # the min-anchored grid: the far wall straddles a border
    c = plain.cells(np.stack([rng.normal(4.013, 0.003, 500), np.full(500, 1.0)], 1))[1]
    assert len(np.unique(c)) == 2


def test_flying_pixels_are_dropped_but_the_foreground_edge_stays():
    from sgtool.floorplan.occupancy import depth_edges

    depth = np.full((5, 8), 3.0)
    depth[:, :3] = 1.0  # an object in front, its edge at column 2
    depth[:, 3] = 2.0  # a mixed pixel between it and the wall
    edges = depth_edges(depth, 0.05)
    assert not edges[:, :3].any()  # the object's pixels, its edge column included, stay
    assert edges[:, 3].all() and edges[:, 4].all()  # mixed pixel and the wall next to it go
    assert not edges[:, 5:].any()


def test_spill_past_a_wall_is_dropped_but_an_edge_sliver_stays():
    from sgtool.floorplan.occupancy import _spill

    hits = np.zeros((3, 6), dtype=np.int64)
    hits[:, 1] = 3  # spill: outside the wall (column 0 unknown)
    hits[:, 2] = 400  # the wall
    hits[1, 4] = 3  # a sliver beside an object edge (column 5 free floor)
    hits[1, 3] = 400
    occupied = hits >= 2
    free = np.zeros_like(occupied)
    free[:, 5] = True
    free[[0, 2], 3:5] = True
    spill = _spill(hits, occupied, free, 4.0)
    assert spill[:, 1].all() and spill.sum() == 3
