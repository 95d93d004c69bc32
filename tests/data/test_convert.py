"""`sgtool convert REC OUT`: every format to the generic folder, selection, never corrupting OUT."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sgtool.data import open_sequence
from tests.data.recordings import write_sens


def _same_frames(a, b, rgb_atol=0.0, depth_atol=0.0):
    assert len(a) == len(b)
    for fa, fb in zip(a, b, strict=True):
        np.testing.assert_allclose(fa.rgb, fb.rgb, atol=rgb_atol)
        np.testing.assert_allclose(fa.depth_m, fb.depth_m, atol=depth_atol)
        assert fa.timestamp == pytest.approx(fb.timestamp, abs=1e-9)
        if fa.c2w is None:
            assert fb.c2w is None
        else:
            np.testing.assert_allclose(fa.c2w, fb.c2w, atol=1e-9)
        if fa.labels is not None:
            np.testing.assert_array_equal(fa.labels, fb.labels)


def test_folder_round_trip_with_labels_poses_and_selection(make_folder, tmp_path, sgtool_cli):
    src, _ = make_folder(5)
    out = tmp_path / "out"
    code, stdout, err = sgtool_cli("convert", src, out, "--start", "1", "--stride", "2",
                                   "--max-frames", "2")  # fmt: skip
    assert code == 0, err
    assert "2 frames" in stdout and "with poses and labels" in stdout
    a = open_sequence(src, start=1, stop=5, stride=2, downscale=1.0)
    b = open_sequence(out, downscale=1.0)
    assert b.format_name == "folder"
    _same_frames(a, b)  # PNG colour, millimetre depth: bit-exact
    assert (out / "timestamps.txt").read_text().split() == [f"{t:.9f}" for t in (1 / 30, 3 / 30)]
    assert json.loads((out / "camera.json").read_text())["source"]["format"] == "folder"


def test_existing_out_is_refused_then_replaced_whole(make_folder, tmp_path, sgtool_cli,
                                                     one_line_error):  # fmt: skip
    src, _ = make_folder(3)
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    code, _, err = sgtool_cli("convert", src, out)
    one_line_error(code, err, str(out), "--overwrite")
    assert [p.name for p in out.iterdir()] == ["keep.txt"]

    # a frame that cannot be read: the error names it and OUT is untouched
    (src / "depth" / "2.png").write_bytes(b"not a png")
    code, _, err = sgtool_cli("convert", src, out, "--overwrite")
    one_line_error(code, err, "2.png")
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]  # no leftovers

    src2, _ = make_folder(2, name="seq2")
    code, _, err = sgtool_cli("convert", src2, out, "--overwrite")
    assert code == 0, err
    assert not (out / "keep.txt").exists() and len(open_sequence(out)) == 2


def test_sens_converts_with_registration_and_poses(tmp_path, sgtool_cli):
    from tests.data.conftest import fake_frames

    frames = [(r, d, c) for r, d, _, c in fake_frames(3, 32, 24)]
    K = np.array([[30.0, 0, 15.5], [0, 31.0, 11.5], [0, 0, 1]])
    sens = write_sens(tmp_path / "a.sens", frames, K, K)
    out = tmp_path / "out"
    code, _, err = sgtool_cli("convert", sens, out)
    assert code == 0, err
    # colour 8-bit, depth millimetres: within half a step of the .sens frames
    _same_frames(open_sequence(sens, downscale=1.0), open_sequence(out, downscale=1.0),
                 rgb_atol=0.5 / 255 + 1e-6, depth_atol=0.5e-3 + 1e-6)  # fmt: skip
    assert (out / "poses.txt").is_file()


def test_mkv_converts(tmp_path, sgtool_cli):
    pytest.importorskip("av")
    from tests.data.recordings import write_k4a_mkv
    from tests.data.test_mkv import COLOR, DEPTH, _scene
    from tests.data.test_registration import _extrinsic

    colors, depths = _scene(1)
    mkv = write_k4a_mkv(tmp_path / "r.mkv", colors, depths, DEPTH, COLOR, _extrinsic())
    out = tmp_path / "out"
    code, _, err = sgtool_cli("convert", mkv, out, "--no-register-depth")
    assert code == 0, err
    a = open_sequence(mkv, downscale=1.0, register_depth=False)
    b = open_sequence(out, downscale=1.0)
    assert (b.camera.width, b.camera.height) == (320, 288)
    _same_frames(a, b, rgb_atol=0.5 / 255 + 1e-6, depth_atol=0.5e-3 + 1e-6)
    assert not (out / "poses.txt").exists()


def test_tum_converts(tum_fr1_xyz, tmp_path, sgtool_cli):
    out = tmp_path / "out"
    code, _, err = sgtool_cli("convert", tum_fr1_xyz, out, "--max-frames", "2")
    assert code == 0, err
    a = open_sequence(tum_fr1_xyz, stop=2, downscale=1.0)
    b = open_sequence(out, downscale=1.0)
    # undistorted colour rounded to 8 bits; TUM's depth (1/5000 m) rounded to millimetres
    _same_frames(a, b, rgb_atol=0.5 / 255 + 1e-6, depth_atol=0.5e-3 + 1e-6)


@pytest.mark.slow
def test_slam_on_converted_folder_matches_the_source(tmp_path, sgtool_cli):
    """`sgtool slam` on `sgtool convert`'s output gives the source's ATE (a synthetic scene,
    Replica layout: depth 1/6553.5 m and JPEG colour, rewritten as millimetres and PNG)."""
    from sgtool.synth import SynthConfig, write_scene

    src = tmp_path / "synth"
    write_scene(src, SynthConfig(frames=6, width=160, height=120, seed=3))
    out = tmp_path / "conv"
    code, _, err = sgtool_cli("convert", src, out)
    assert code == 0, err
    ates = []
    for seq in (src, out):
        run = tmp_path / f"run-{seq.name}"
        code, _, err = sgtool_cli("slam", seq, "--out", run, "--recipe", "synthetic",
                                  "--semantics", "none", "--set", "data.downscale=1.0")  # fmt: skip
        assert code == 0, err
        ates.append(json.loads((run / "metrics.json").read_text())["ate_rmse_cm"])
    assert ates[0] < 2.0
    assert ates[1] == pytest.approx(ates[0], abs=0.05), ates
