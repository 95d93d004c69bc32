"""Loaders of the fabricated formats return exactly what was written (values, units, poses)."""

from __future__ import annotations

import numpy as np
import pytest

from sgtool.data import FORMATS, IGNORE_LABEL, open_sequence
from sgtool.data.detect import detect_format


def _expected_labels(raw: np.ndarray, ignore: int = 0) -> np.ndarray:
    out = raw.astype(np.int64)
    out[raw == ignore] = IGNORE_LABEL
    return out


def test_folder_format_values(make_folder):
    root, frames = make_folder(3)
    assert detect_format(root) == "folder"
    seq = open_sequence(root)
    assert seq.format_name == "folder" and len(seq) == 3
    assert (seq.camera.fx, seq.camera.fy, seq.camera.cx, seq.camera.cy) == (30.0, 31.0, 15.5, 11.5)
    for i, (rgb, depth, labels, c2w) in enumerate(frames):
        f = seq[i]
        np.testing.assert_allclose(f.rgb, rgb.astype(np.float32) / 255, atol=1e-6)
        np.testing.assert_allclose(f.depth_m, depth.astype(np.float32) / 1000, rtol=1e-6)
        assert f.depth_m[0, 0] == 0.0
        np.testing.assert_array_equal(f.labels, _expected_labels(labels))
        np.testing.assert_allclose(f.c2w, c2w)
        assert f.rgb.dtype == np.float32 and f.depth_m.dtype == np.float32
        assert f.labels.dtype == np.int64 and f.c2w.dtype == np.float64


def test_scannet_resizes_colour_and_marks_invalid_pose(make_scannet):
    root, frames = make_scannet(3)
    assert detect_format(root) == "scannet"
    seq = open_sequence(root)
    assert (seq.camera.width, seq.camera.height) == (32, 24)
    f0, f1 = seq[0], seq[1]
    assert f0.rgb.shape == (24, 32, 3)
    # colour written as a 2x nearest upsampling: area-resizing to the depth size recovers it
    np.testing.assert_allclose(f0.rgb, frames[0][0] / 255.0, atol=1e-6)
    np.testing.assert_allclose(f0.depth_m, frames[0][1] / 1000.0, rtol=1e-6)
    np.testing.assert_array_equal(f0.labels, _expected_labels(frames[0][2]))
    np.testing.assert_allclose(f0.c2w, frames[0][3])
    assert f1.c2w is None
    assert any("invalid" in w for w in seq.warnings)


def test_semnerf_values(make_semnerf):
    root, frames = make_semnerf(2)
    assert detect_format(root) == "replica_semnerf"
    seq = open_sequence(root)
    assert seq.camera.fx == 16.0  # 90 degree field of view over 32 pixels
    f = seq[1]
    np.testing.assert_allclose(f.depth_m, frames[1][1] / 1000.0, rtol=1e-6)
    np.testing.assert_array_equal(f.labels, _expected_labels(frames[1][2]))
    np.testing.assert_allclose(f.c2w, frames[1][3])


def test_tum_association_gaps_and_preset(make_tum):
    root, frames = make_tum(4)
    assert detect_format(root) == "tum"
    seq = open_sequence(root)
    assert seq.preset == "freiburg3" and seq.camera.fx == 535.4
    assert len(seq) == 3  # the last colour image has no depth within 20 ms
    assert any("no depth image within 20 ms" in w for w in seq.warnings)
    f = seq[2]
    np.testing.assert_allclose(f.depth_m, frames[2][1] / 5000.0, rtol=1e-6)
    assert f.timestamp == pytest.approx(1000.0 + 2 / 30, abs=1e-6)
    # ground truth at 100 Hz starting 20 ms early: nearest entry j = round((t - t0 + 0.02) * 100)
    j = round((2 / 30 + 0.02) * 100)
    assert f.c2w[0, 3] == pytest.approx(j * 0.01, abs=1e-9)
    a = j * 0.01  # quaternion (0, 0, sin a, cos a): rotation of 2a about z
    np.testing.assert_allclose(
        f.c2w[:2, :2], [[np.cos(2 * a), -np.sin(2 * a)], [np.sin(2 * a), np.cos(2 * a)]], atol=1e-6
    )


def test_format_override_and_unknown(make_folder):
    from sgtool.errors import ConfigError

    root, _ = make_folder(2)
    assert open_sequence(root, format="folder").format_name == "folder"
    with pytest.raises(ConfigError, match="unknown format"):
        open_sequence(root, format="nope")
    from sgtool.data.detect import _OPENERS

    # every format has an opener and a detector, and the recordings are among them
    assert set(FORMATS) == set(_OPENERS)
    assert set(FORMATS) >= {"replica", "replica_semnerf", "tum", "scannet", "folder", "mkv"}
    assert set(FORMATS) >= {"rosbag", "realsense", "record3d", "stray"}


def test_frame_range_and_stride(make_folder):
    root, frames = make_folder(5)
    seq = open_sequence(root, start=1, stop=5, stride=2)
    assert len(seq) == 2
    assert [seq[i].source_index for i in range(2)] == [1, 3]
    assert [seq[i].index for i in range(2)] == [0, 1]
    np.testing.assert_allclose(seq[1].c2w, frames[3][3])


def test_folder_distortion_undistorts_colour_bilinear_and_depth_nearest(make_folder):
    import json

    import cv2

    root, frames = make_folder(1)
    cam = json.loads((root / "camera.json").read_text())
    dist = [0.2, -0.3, 0.001, -0.002, 0.1]
    cam["distortion"] = dist
    (root / "camera.json").write_text(json.dumps(cam))
    seq = open_sequence(root)
    assert seq.camera.distortion is None and seq.raw_camera.distortion == tuple(dist)
    f = seq[0]
    k = seq.raw_camera.K
    mx, my = cv2.initUndistortRectifyMap(k, np.array(dist), None, k, (32, 24), cv2.CV_32FC1)
    ref_depth = cv2.remap(frames[0][1].astype(np.float32), mx, my, cv2.INTER_NEAREST) / 1000
    np.testing.assert_allclose(f.depth_m, ref_depth, rtol=1e-6)
    assert np.isin(np.round(f.depth_m[f.depth_m > 0] * 1000), frames[0][1]).all()
    ref_rgb = cv2.remap(frames[0][0].astype(np.float32) / 255, mx, my, cv2.INTER_LINEAR)
    np.testing.assert_allclose(f.rgb, ref_rgb, atol=1e-5)
    assert not np.allclose(f.rgb, frames[0][0] / 255.0, atol=0.05)
    # labels: nearest, and pixels mapped from outside the raw image are void (-1), not class 0
    raw_labels = frames[0][2].astype(np.float32)
    raw_labels[raw_labels == 0] = -1  # label_ignore [0] in camera.json
    ref_labels = cv2.remap(raw_labels, mx, my, cv2.INTER_NEAREST, borderValue=-1.0)
    np.testing.assert_array_equal(f.labels, ref_labels.astype(np.int64))
    outside = (mx < -0.5) | (mx > 31.5) | (my < -0.5) | (my > 23.5)
    assert outside.any() and (f.labels[outside] == -1).all() and (f.depth_m[outside] == 0).all()
