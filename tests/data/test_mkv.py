"""Azure Kinect / Orbbec .mkv: a synthetic recording written with PyAV, and the real sample."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

pytest.importorskip("av")

from sgtool.data import open_sequence  # noqa: E402
from sgtool.data.registration import register_depth  # noqa: E402
from sgtool.geometry.camera import Camera  # noqa: E402
from tests.conftest import shared_data  # noqa: E402
from tests.data.recordings import textured, write_k4a_mkv  # noqa: E402
from tests.data.test_registration import _extrinsic, _raycast  # noqa: E402

DEPTH = Camera(
    320, 288, 252.3, 252.4, 163.4, 167.9, (0.55, -0.02, 2e-5, -7e-5, -0.003, 0.89, 0.086, -0.014)
)
COLOR = Camera(1280, 720, 611.8, 611.9, 639.3, 365.9)


def _scene(n: int = 2):
    depth_m, _ = _raycast(DEPTH, np.eye(4))
    depth_mm = np.round(depth_m * 1000).astype(np.uint16)
    colors = [textured(COLOR.height, COLOR.width, seed=k) for k in range(n)]
    depths = [depth_mm.copy() for _ in range(n)]
    for k, d in enumerate(depths):
        d[:, : 10 * k] = 0  # frames differ
    return colors, depths


@pytest.fixture(scope="module")
def mkv(tmp_path_factory):
    colors, depths = _scene()
    path = tmp_path_factory.mktemp("mkv") / "rec.mkv"
    write_k4a_mkv(path, colors, depths, DEPTH, COLOR, _extrinsic())
    return path, colors, depths


def test_calibration_and_frames_read_back(mkv):
    path, colors, depths = mkv
    seq = open_sequence(path, downscale=1.0)
    assert seq.format_name == "mkv" and len(seq) == 2
    rig = seq.rig
    for got, want in ((rig.depth_camera, DEPTH), (rig.color_camera, COLOR)):
        for k in ("width", "height", "fx", "fy", "cx", "cy"):
            assert getattr(got, k) == pytest.approx(getattr(want, k), abs=1e-9), k
    np.testing.assert_allclose(rig.depth_camera.distortion, DEPTH.distortion, atol=1e-12)
    np.testing.assert_allclose(rig.depth_to_color, _extrinsic(), atol=1e-12)
    assert [f.timestamp for f in seq] == pytest.approx([0.0, 0.2])
    for k, f in enumerate(seq):
        # colour: the source within JPEG rounding (4:2:0 chroma; swapped channels: mean ~50)
        err = np.abs(f.rgb * 255 - colors[k].astype(np.float32))
        assert err.mean() < 2.5 and err.max() < 24, (err.mean(), err.max())
        # depth: exactly the registration of the stored millimetres
        want = register_depth(depths[k] / np.float32(1000), DEPTH, COLOR, _extrinsic())
        np.testing.assert_array_equal(f.depth_m, want)
    # ... which is the colour camera's view of the scene (within the 1 mm storage step)
    truth, _ = _raycast(COLOR, _extrinsic())
    d = seq[0].depth_m
    same = cv2.erode((d > 0).astype(np.uint8), np.ones((5, 5))).astype(bool)
    steep = np.abs(np.gradient(truth)[0]) + np.abs(np.gradient(truth)[1]) > 0.01
    ok = same & ~cv2.dilate(steep.astype(np.uint8), np.ones((5, 5))).astype(bool)
    assert ok.mean() > 0.5
    assert np.abs(d[ok] - truth[ok]).max() < 1.5e-3


def test_register_depth_false_keeps_the_depth_frame(mkv):
    path, colors, depths = mkv
    seq = open_sequence(path, downscale=1.0, register_depth=False)
    f = seq[1]
    assert f.depth_m.shape == (288, 320)
    valid = f.depth_m > 0
    assert valid.mean() > 0.6
    # the stored millimetres, undistorted (nearest neighbour) by the shared pipeline
    maps = cv2.initUndistortRectifyMap(DEPTH.K, np.array(DEPTH.distortion), None, DEPTH.K,
                                       (320, 288), cv2.CV_32FC1)  # fmt: skip
    raw = cv2.remap(depths[1].astype(np.float32), *maps, cv2.INTER_NEAREST) / 1000
    np.testing.assert_allclose(f.depth_m[valid], raw[valid], rtol=1e-6)


@pytest.mark.parametrize("codec", ["NV12", "YUY2", "BGRA"])
def test_raw_colour_codecs(tmp_path, codec):
    colors, depths = _scene(1)
    path = write_k4a_mkv(
        tmp_path / "r.mkv", colors, depths, DEPTH, COLOR, _extrinsic(), codec=codec
    )
    f = open_sequence(path, downscale=1.0)[0]
    err = np.abs(f.rgb * 255 - colors[0].astype(np.float32))
    # BGRA is lossless; NV12 / YUY2 round through 8-bit YUV with subsampled chroma
    # (measured: NV12 mean 3.2, YUY2 2.4; swapped chroma or channels give tens)
    assert err.max() <= (0.51 if codec == "BGRA" else 32), err.max()
    assert err.mean() < (0.01 if codec == "BGRA" else 4.0)


def test_unpaired_frames_are_dropped_and_counted(tmp_path, sgtool_cli):
    colors, depths = _scene(3)
    path = write_k4a_mkv(tmp_path / "r.mkv", colors, depths[:2], DEPTH, COLOR, _extrinsic())
    seq = open_sequence(path)
    assert len(seq) == 2
    code, out, _ = sgtool_cli("info", path)
    assert code == 0
    assert "1 colour and 0 depth frames have no partner" in out


def test_bad_mkv_files(tmp_path, sgtool_cli, one_line_error):
    colors, depths = _scene(2)
    good = write_k4a_mkv(tmp_path / "good.mkv", colors, depths, DEPTH, COLOR, _extrinsic())
    data = good.read_bytes()
    trunc = tmp_path / "trunc.mkv"
    trunc.write_bytes(data[: int(len(data) * 0.7)])
    code, _, err = sgtool_cli("info", trunc, "--check")
    one_line_error(code, err, str(trunc))
    assert "truncated" in err

    # a recorder killed mid-file: the segment size is "unknown"; the complete frames are read
    # and info says the file was not finalised
    from sgtool.data.mkv import _vint

    raw = bytearray(data)
    hsize, hlen, _ = _vint(raw, 4)
    seg_at = 4 + hlen + hsize + 4
    assert _vint(raw, seg_at)[1] == 8
    raw[seg_at : seg_at + 8] = b"\x01" + b"\xff" * 7
    killed = tmp_path / "killed.mkv"
    killed.write_bytes(bytes(raw[: int(len(raw) * 0.95)]))
    code, out, err = sgtool_cli("info", killed, "--check")
    assert code == 0, err
    assert "frames      1" in out and "not finalised" in out

    codec = write_k4a_mkv(tmp_path / "mpeg4.mkv", colors, depths, DEPTH, COLOR, _extrinsic(),
                          codec="mpeg4")  # fmt: skip
    code, _, err = sgtool_cli("info", codec)
    one_line_error(code, err, str(codec), "'mpeg4'", "MJPEG")

    nocal = write_k4a_mkv(tmp_path / "nocal.mkv", colors, depths, DEPTH, COLOR, _extrinsic(),
                          calibration=False)  # fmt: skip
    code, _, err = sgtool_cli("info", nocal)
    one_line_error(code, err, str(nocal), "calibration.json")

    junk = tmp_path / "junk.mkv"
    junk.write_bytes(data[:200])
    code, _, err = sgtool_cli("info", junk, "--format", "mkv")
    one_line_error(code, err, str(junk))


def test_real_azure_kinect_sample_registers():
    path = shared_data("azure_kinect_sample") / "recording.mkv"
    seq = open_sequence(path, downscale=0.5)
    assert seq.format_name == "mkv" and len(seq) == 1
    assert (seq.camera.width, seq.camera.height) == (640, 360)
    # the SDK's 720p / NFOV unbinned intrinsics of this device
    assert seq.rig.color_camera.fx == pytest.approx(0.47796511650085449 * 1280, rel=1e-9)
    assert seq.rig.depth_camera.cx == pytest.approx(0.51296979188919067 * 1024 - 192.5, rel=1e-9)
    f = seq[0]
    d = f.depth_m[f.depth_m > 0]
    assert 0.4 < d.size / f.depth_m.size < 0.7  # the NFOV hexagon covers part of the colour view
    assert 1.2 < np.median(d) < 1.7
    # registered: the depth camera's own view (depth frame) covers the same surfaces
    raw = open_sequence(path, downscale=1.0, register_depth=False)[0].depth_m
    assert abs(np.median(raw[raw > 0]) - np.median(d)) < 0.1


@pytest.mark.slow
def test_real_azure_kinect_sample_maps(tmp_path, sgtool_cli):
    """`sgtool info`, `convert` and `slam` on the real recording (its one capture)."""
    path = shared_data("azure_kinect_sample") / "recording.mkv"
    code, out, err = sgtool_cli("info", path)
    assert code == 0, err
    assert "format      mkv" in out and "resolution  1280x720" in out
    code, _, err = sgtool_cli("convert", path, tmp_path / "conv")
    assert code == 0, err
    run = tmp_path / "run"
    code, _, err = sgtool_cli("slam", path, "--out", run, "--set", "data.downscale=0.25")
    assert code == 0, err
    import json

    m = json.loads((run / "metrics.json").read_text())
    # the chosen recipe (rgbd-hd) crops 2 px per side after the 0.25 downscale
    assert m["frames"] == 1 and m["resolution"] == [316, 176]
    assert m["psnr_db"] > 25


def test_random_access_reads_the_same_packets(mkv):
    path = mkv[0]
    seq = open_sequence(path)
    keys = [e.key for e in seq.entries]
    in_order = [seq._packets(k) for k in keys]
    for k in (1, 0, 1, 1, 0):
        assert seq._packets(keys[k]) == in_order[k]
    assert in_order[0] != in_order[1]


def test_random_access_seeks_in_a_longer_recording(tmp_path):
    # 4 s at 4 fps: reading out of order seeks (more than 2 s apart) or rescans
    rng = np.random.default_rng(1)
    n = 16
    colors = [np.full((720, 1280, 3), 8 * k, np.uint8) for k in range(n)]
    depths = [rng.integers(500, 4000, size=(288, 320)).astype(np.uint16) for _ in range(n)]
    path = write_k4a_mkv(tmp_path / "long.mkv", colors, depths, DEPTH, COLOR, _extrinsic(), fps=4)
    seq = open_sequence(path)
    assert len(seq) == n
    keys = [e.key for e in seq.entries]
    for k in (15, 2, 13, 14, 0, 9):
        _, dbytes = seq._packets(keys[k])
        np.testing.assert_array_equal(np.frombuffer(dbytes, ">u2").reshape(288, 320), depths[k])
