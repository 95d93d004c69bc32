"""`sgtool info`: what it reports for a synthetic scene, real TUM data and a fabricated folder."""

from __future__ import annotations

import json

import numpy as np
import pytest


@pytest.fixture(scope="module")
def small_synth(tmp_path_factory):
    from sgtool.synth import SynthConfig, write_scene

    return write_scene(tmp_path_factory.mktemp("info") / "x", SynthConfig(frames=6, seed=4))


def test_info_synth_text(sgtool_cli, small_synth):
    code, out, err = sgtool_cli("info", small_synth)
    assert code == 0, err
    rows = dict(line.split(None, 1) for line in out.splitlines() if line.strip())
    assert rows["format"] == "replica" and rows["frames"] == "6"
    assert rows["resolution"] == "320x240"
    assert rows["gt"] == "poses    yes" and rows["labels"] == "yes"
    assert rows["mesh"] == str(small_synth / "mesh.ply")
    assert rows["classes"].startswith("13: floor, wall, ceiling")


def test_info_json_depth_range_matches_frames(sgtool_cli, small_synth):
    from sgtool.data import open_sequence

    code, out, _ = sgtool_cli("info", small_synth, "--json")
    d = json.loads(out)
    seq = open_sequence(small_synth)
    sampled = d["depth_m"]["sampled_frames"]
    assert sampled == [0, 1, 2, 4, 5]  # five frames spread over the sequence
    depths = np.concatenate([seq[i].depth_m.ravel() for i in sampled])
    assert d["depth_m"]["min"] == pytest.approx(float(depths[depths > 0].min()))
    assert d["depth_m"]["max"] == pytest.approx(float(depths.max()))
    assert d["intrinsics"] == {"fx": 192.0, "fy": 192.0, "cx": 159.5, "cy": 119.5}
    assert d["frames_with_pose"] == 6 and d["warnings"] == []


def test_info_tum_real(sgtool_cli, tum_fr1_xyz):
    code, out, err = sgtool_cli("info", tum_fr1_xyz, "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["format"] == "tum" and d["frames"] == 37 and d["gt_poses"]
    assert d["frames_with_pose"] == 37 and d["camera_preset"] == "freiburg1" and d["undistorted"]
    assert not d["labels"] and d["mesh"] is None


def test_info_reports_warnings(sgtool_cli, make_scannet):
    root, _ = make_scannet(3)
    code, out, err = sgtool_cli("info", root)
    assert code == 0, err
    assert "format      scannet" in out and "frames      3" in out
    assert "gt poses    yes (2 of 3 frames)" in out
    assert "warning     1 frames have invalid (-inf) poses" in out
