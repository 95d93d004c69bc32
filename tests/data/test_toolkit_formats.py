"""ScanNet .sens, nerfstudio transforms.json and Redwood trajectory.log: files written by the
tests, read back."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sgtool.data import open_sequence
from tests.data.conftest import fake_frames
from tests.data.recordings import write_nerfstudio, write_redwood, write_sens

K = np.array([[30.0, 0, 15.5], [0, 31.0, 11.5], [0, 0, 1]])


def _frames(n=3, w=32, h=24):
    return [(rgb, depth, c2w) for rgb, depth, _, c2w in fake_frames(n, w, h)]


# ---------------------------------------------------------------- ScanNet .sens


def test_sens_reads_back(tmp_path):
    frames = _frames(3)
    frames[1] = (frames[1][0], frames[1][1], None)  # an invalid (-inf) pose
    path = write_sens(tmp_path / "scene.sens", frames, K, K, timestamps_us=[0, 33_000, 66_000])
    seq = open_sequence(path, downscale=1.0)
    assert seq.format_name == "sens" and len(seq) == 3 and seq.name == "scene"
    assert "1 frames have an invalid (-inf) pose" in seq.warnings
    for k, f in enumerate(seq):
        np.testing.assert_array_equal(np.round(f.rgb * 255), frames[k][0])  # PNG: exact
        # identity extrinsic, same intrinsics: registration returns the stored millimetres
        np.testing.assert_allclose(f.depth_m, frames[k][1] / 1000.0, rtol=1e-6)
        if frames[k][2] is None:
            assert f.c2w is None
        else:
            np.testing.assert_allclose(f.c2w, frames[k][2], atol=1e-6)  # float32 in the file
    assert [f.timestamp for f in seq] == pytest.approx([0.0, 0.033, 0.066])


def test_sens_colour_larger_than_depth_is_registered(tmp_path):
    # ScanNet-like: colour at twice the depth resolution, a flat wall at 2 m
    depth = np.full((24, 32), 2000, np.uint16)
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:, 32:] = 255
    Kc = np.array([[60.0, 0, 31.5], [0, 62.0, 23.5], [0, 0, 1]])
    path = write_sens(tmp_path / "s.sens", [(rgb, depth, np.eye(4))], Kc, K, color_compression=2)
    f = open_sequence(path, downscale=1.0)[0]
    assert f.depth_m.shape == (48, 64)
    inner = f.depth_m[1:-1, 1:-1]
    assert np.all(inner == pytest.approx(2.0, abs=1e-5))
    g = open_sequence(path, downscale=1.0, register_depth=False)[0]
    assert g.rgb.shape == (24, 32, 3) and np.all(g.depth_m[g.depth_m > 0] == 2.0)
    # the colour's left/right halves land on the depth image's left/right halves
    assert g.rgb[:, :15].mean() < 0.05 and g.rgb[:, 17:].mean() > 0.95


def test_bad_sens_files(tmp_path, sgtool_cli, one_line_error):
    frames = _frames(2)
    bad_version = write_sens(tmp_path / "v3.sens", frames, K, K, version=3)
    code, _, err = sgtool_cli("info", bad_version, "--format", "sens")
    one_line_error(code, err, str(bad_version), "bad .sens header", "version 3")

    good = write_sens(tmp_path / "good.sens", frames, K, K).read_bytes()
    cut = tmp_path / "cut.sens"
    cut.write_bytes(good[: len(good) - 100])
    code, _, err = sgtool_cli("info", cut)
    one_line_error(code, err, str(cut), "frame 1", "truncated")
    head = tmp_path / "head.sens"
    head.write_bytes(good[:100])
    code, _, err = sgtool_cli("info", head)
    one_line_error(code, err, str(head), "bad .sens header")

    codec = write_sens(tmp_path / "c.sens", frames, K, K, color_compression=7)
    code, _, err = sgtool_cli("info", codec)
    one_line_error(code, err, str(codec), "colour compression 7 is not supported")


# ---------------------------------------------------------------- nerfstudio


NS_CAM = {"fl_x": 30.0, "fl_y": 31.0, "cx": 15.5, "cy": 11.5, "w": 32, "h": 24}


def test_nerfstudio_reads_back_with_opencv_poses(tmp_path):
    frames = _frames(3)
    root = write_nerfstudio(tmp_path / "ns", frames, NS_CAM)
    for path in (root, root / "transforms.json"):
        seq = open_sequence(path, downscale=1.0)
        assert seq.format_name == "nerfstudio" and len(seq) == 3
        for k, f in enumerate(seq):
            np.testing.assert_array_equal(np.round(f.rgb * 255), frames[k][0])
            np.testing.assert_allclose(f.depth_m, frames[k][1] / 1000.0, rtol=1e-6)
            np.testing.assert_allclose(f.c2w, frames[k][2], atol=1e-12)
    # OpenGL -> OpenCV: a camera looking down -z in the json looks down +z here
    d = json.loads((root / "transforms.json").read_text())
    gl = np.array(d["frames"][0]["transform_matrix"])
    assert np.allclose(seq[0].c2w[:3, 2], -gl[:3, 2])


def test_nerfstudio_low_resolution_depth_and_bad_input(tmp_path, sgtool_cli, one_line_error):
    frames = [(np.repeat(np.repeat(r, 2, 0), 2, 1), d, c) for r, d, c in _frames(2)]
    cam = {**NS_CAM, "w": 64, "h": 48, "fl_x": 60.0, "fl_y": 62.0, "cx": 31.5, "cy": 23.5}
    root = write_nerfstudio(tmp_path / "ns", frames, cam)
    f = open_sequence(root, downscale=1.0)[0]
    assert f.rgb.shape == (24, 32, 3)  # colour resized to the depth's size, K with it
    seq = open_sequence(root, downscale=1.0)
    assert seq.camera.fx == pytest.approx(30.0) and seq.camera.cx == pytest.approx(15.5)

    d = json.loads((root / "transforms.json").read_text())
    del d["frames"][1]["depth_file_path"]
    (root / "transforms.json").write_text(json.dumps(d))
    code, _, err = sgtool_cli("info", root, "--format", "nerfstudio")
    one_line_error(code, err, "transforms.json", "frame 1", "depth_file_path")


# ---------------------------------------------------------------- Redwood / ICL-NUIM


def test_redwood_reads_back(tmp_path):
    frames = _frames(3)
    root = write_redwood(tmp_path / "rw", frames, K)
    seq = open_sequence(root, downscale=1.0)
    assert seq.format_name == "redwood" and len(seq) == 3
    assert seq.camera.fx == 30.0 and seq.camera.cy == 11.5
    for k, f in enumerate(seq):
        np.testing.assert_array_equal(np.round(f.rgb * 255), frames[k][0])
        np.testing.assert_allclose(f.depth_m, frames[k][1] / 1000.0, rtol=1e-6)
        np.testing.assert_allclose(f.c2w, frames[k][2], atol=1e-12)


def test_redwood_bad_trajectory(tmp_path, sgtool_cli, one_line_error):
    root = write_redwood(tmp_path / "rw", _frames(2), None)
    assert "PrimeSense" in " ".join(open_sequence(root).warnings)
    log = root / "trajectory.log"
    log.write_text("\n".join(log.read_text().splitlines()[:-2]) + "\n")
    code, _, err = sgtool_cli("info", root)
    one_line_error(code, err, str(log), "multiple of 5")
    log.write_text("0 0 7\n" + "\n".join(["1 0 0 0", "0 1 0 0", "0 0 1 0", "0 0 0 1"]) + "\n")
    code, _, err = sgtool_cli("info", root)
    one_line_error(code, err, str(log), "frame 7")
