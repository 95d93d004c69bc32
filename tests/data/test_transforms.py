"""Frame range, downscale and crop: intrinsics stay consistent with the resized images."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sgtool.data import open_sequence
from sgtool.data.resize import EDGE_SPREAD, nearest_resize


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from sgtool.synth import SynthConfig, write_scene

    return write_scene(
        tmp_path_factory.mktemp("tf") / "s", SynthConfig(frames=3, width=200, height=150, seed=1)
    )


def _mesh_scene(path):
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(path))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return rc


@pytest.mark.parametrize("downscale, crop", [(1.0, 0), (0.5, 0), (0.5, 6), (0.3, 2), (1.0, 10)])
def test_intrinsics_follow_downscale_and_crop(scene, downscale, crop):
    import open3d as o3d

    seq = open_sequence(scene, downscale=downscale, crop=crop)
    cam = seq.camera
    w, h = round(200 * downscale), round(150 * downscale)
    sx, sy = w / 200, h / 150
    assert (cam.width, cam.height) == (w - 2 * crop, h - 2 * crop)
    assert cam.fx == pytest.approx(120.0 * sx) and cam.fy == pytest.approx(120.0 * sy)
    assert cam.cx == pytest.approx((99.5 + 0.5) * sx - 0.5 - crop)
    assert cam.cy == pytest.approx((74.5 + 0.5) * sy - 0.5 - crop)
    f = seq[1]
    assert f.depth_m.shape == (cam.height, cam.width) == f.labels.shape == f.rgb.shape[:2]
    # every back-projected pixel lies on the mesh: the intrinsics match the resized image
    v, u = np.nonzero(f.depth_m > 0)
    z = f.depth_m[v, u].astype(np.float64)
    pc = np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z], 1)
    pw = pc @ f.c2w[:3, :3].T + f.c2w[:3, 3]
    d = _mesh_scene(seq.mesh_path).compute_distance(o3d.core.Tensor(pw.astype(np.float32)))
    if downscale == 1.0:
        assert np.median(d.numpy()) < 1e-3  # exact up to the 0.15 mm depth quantisation
    else:
        # nearest depth sampling reads a source pixel up to half a source pixel off the
        # target pixel's centre: bounded by that footprint
        assert np.median(d.numpy()) < 0.5 * np.median(z) / 120.0


@pytest.mark.parametrize("downscale, crop", [(0.5, 6), (0.3, 2)])
def test_downscaled_colour_matches_a_render_with_the_scaled_intrinsics(scene, downscale, crop):
    """Area-downscaled colour ~ the room rendered directly with seq.camera; shifting the
    principal point by half a pixel (the classic centre-convention bug) matches worse."""
    from dataclasses import replace

    from sgtool.synth import RoomRenderer, build_room

    seq = open_sequence(scene, downscale=downscale, crop=crop)
    f = seq[2]
    renderer = RoomRenderer(build_room(1))
    err = {}
    for shift in (-0.5, 0.0, 0.5):
        cam = replace(seq.camera, cx=seq.camera.cx + shift, cy=seq.camera.cy + shift)
        rgb, _, _ = renderer.render(cam, f.c2w)
        err[shift] = np.abs(rgb - f.rgb).mean()
    assert err[0.0] < 0.8 * min(err[-0.5], err[0.5]), err


def test_downscale_keeps_raw_label_values_and_averages_depth_blocks(scene):
    full = open_sequence(scene)[0]
    half = open_sequence(scene, downscale=0.5)[0]
    assert set(np.unique(half.labels)) <= set(np.unique(full.labels))
    # pixel-centre aligned nearest labels: half (u, v) reads full (2u + 1, 2v + 1)
    np.testing.assert_array_equal(half.labels, full.labels[1::2, 1::2])
    # depth: the mean of each 2x2 block's valid depths where the block is smooth, else 0
    blocks = full.depth_m.reshape(75, 2, 100, 2).transpose(0, 2, 1, 3).reshape(75, 100, 4)
    mean = blocks.mean(-1)
    smooth = (blocks > 0).all(-1) & (np.ptp(blocks, -1) <= EDGE_SPREAD * mean)
    assert smooth.mean() > 0.9
    np.testing.assert_allclose(half.depth_m[smooth], mean[smooth], rtol=1e-6)
    edge = (blocks > 0).all(-1) & (np.ptp(blocks, -1) > EDGE_SPREAD * mean)
    assert edge.sum() > 0 and (half.depth_m[edge] == 0).all()  # no flying pixels
    ref = cv2.resize(full.rgb, (100, 75), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(half.rgb, ref, atol=1e-6)


def test_nearest_resize_centre_alignment():
    img = np.arange(12, dtype=np.int64).reshape(3, 4)
    np.testing.assert_array_equal(nearest_resize(img, 2, 3), img[:, [1, 3]])
    np.testing.assert_array_equal(nearest_resize(img, 8, 6), np.repeat(np.repeat(img, 2, 0), 2, 1))


def test_bad_selection_options(scene):
    from sgtool.errors import ConfigError

    for kwargs, msg in [
        ({"stride": 0}, "stride"),
        ({"start": -1}, "start"),
        ({"downscale": 0}, "downscale"),
        ({"crop": 80}, "crop"),
    ]:
        with pytest.raises(ConfigError, match=msg):
            open_sequence(scene, **kwargs)
    assert len(open_sequence(scene, start=5)) == 0
