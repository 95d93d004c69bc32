"""COLMAP export: pycolmap reads the model back (camera, poses, points, projection)."""

from __future__ import annotations

import numpy as np

from sgtool.export.from_run import export_colmap
from sgtool.run_folder import load_run

from .make_run import corner_run


def test_pycolmap_reads_the_model(tmp_path):
    import pycolmap

    run_dir, scene = corner_run(tmp_path / "run")
    run = load_run(run_dir)
    out = tmp_path / "colmap"
    res = export_colmap(run, out)
    assert res.counts == {"images": 3, "points3D": len(run.map)}
    rec = pycolmap.Reconstruction(str(out))
    assert rec.num_cameras() == 1 and rec.num_images() == 3
    assert rec.num_points3D() == len(run.map)
    cam = rec.cameras[1]
    assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (160, 120)
    c = run.camera
    np.testing.assert_allclose(cam.params, [c.fx, c.fy, c.cx + 0.5, c.cy + 0.5])
    img = rec.find_image_with_name("frame_000001.png")
    w2c = np.linalg.inv(scene.c2w[1])
    np.testing.assert_allclose(img.cam_from_world().matrix(), w2c[:3], atol=1e-9)
    # a Gaussian centre projects where sgtool's camera says (+0.5 pixel-centre offset)
    p = run.map.means[100].double().numpy()
    pc = w2c[:3, :3] @ p + w2c[:3, 3]
    uv = np.array([c.fx * pc[0] / pc[2] + c.cx, c.fy * pc[1] / pc[2] + c.cy])
    np.testing.assert_allclose(img.project_point(p), uv + 0.5, atol=1e-4)
    xyz = np.stack([pt.xyz for pt in rec.points3D.values()])
    cols = np.stack([pt.color for pt in rec.points3D.values()])
    order = np.lexsort(xyz.T)
    ref = run.map.means.double().numpy()
    ref_order = np.lexsort(ref.T)
    np.testing.assert_allclose(xyz[order], ref[ref_order], atol=1e-6)
    ref_cols = np.rint(run.map.rgb.double().numpy() * 255).astype(np.uint8)
    np.testing.assert_array_equal(cols[order], ref_cols[ref_order])


def test_rewrite_replaces_the_folder(tmp_path):
    import pycolmap

    run_dir, _ = corner_run(tmp_path / "run")
    run = load_run(run_dir)
    out = tmp_path / "colmap"
    export_colmap(run, out)
    (out / "stale.txt").write_text("old")
    export_colmap(run, out)
    assert not (out / "stale.txt").exists()
    assert pycolmap.Reconstruction(str(out)).num_images() == 3
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
