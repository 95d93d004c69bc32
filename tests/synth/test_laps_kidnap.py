"""`sgtool synth --laps N` (a path that comes back to its own views) and `--kidnap A:B`."""

from __future__ import annotations

import json
import sys

import cv2
import numpy as np
import pytest

from sgtool.errors import ConfigError
from sgtool.synth import SynthConfig, build_room, lap_trajectory, orbit_trajectory, write_scene
from sgtool.synth.writer import parse_frame_range

#: synth.json's keys before --laps / --kidnap existed (a default scene keeps its bytes)
SETTINGS_BEFORE_LAPS = {
    "generator", "frames", "width", "height", "seed", "depth_noise", "novel",
    "novel_placement", "label_noise", "appearance", "speed", "shake",
}  # fmt: skip


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[N] rotation angle (degrees) between the c2w rotations of a [N, 4, 4] and b."""
    rel = np.einsum("nji,njk->nik", a[:, :3, :3], b[:, :3, :3])
    return np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))


@pytest.mark.parametrize("seed", [0, 3])
def test_later_laps_come_back_to_the_first_laps_views(seed):
    room = build_room(seed)
    c2w = lap_trajectory(room.size, 600, 2, seed)
    pos = c2w[:, :3, 3]
    assert (pos > 0.8).all() and (pos < room.size - 0.8).all()
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    turn = _angle_deg(c2w[:-1], c2w[1:])
    assert 0.005 < step.mean() < 0.015 and step.max() < 0.02  # metres per frame
    assert 1.0 < turn.mean() < 1.5 and turn.max() < 2.0  # degrees per frame (one turn a lap)
    # frame k + 300 revisits frame k: a few cm and degrees off it, not on it
    off = np.linalg.norm(pos[300:] - pos[:300], axis=1)
    ang = _angle_deg(c2w[:300], c2w[300:])
    assert off.max() < 0.10 and ang.max() < 6.0
    assert off.mean() > 0.01  # the laps differ
    # while half a lap away the camera is elsewhere and looks the other way
    assert np.linalg.norm(pos[150] - pos[0]) > 0.5 and _angle_deg(c2w[:1], c2w[150:151])[0] > 120
    for r in c2w[::37, :3, :3]:
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-9)
    # seeded: same seed same path, another seed another one; shake adds orbit's jitter
    np.testing.assert_array_equal(lap_trajectory(room.size, 600, 2, seed), c2w)
    shaky = lap_trajectory(room.size, 600, 2, seed, shake=0.01)
    jitter = orbit_trajectory(room.size, 600, seed, shake=0.01)
    smooth = orbit_trajectory(room.size, 600, seed)
    np.testing.assert_allclose(
        np.linalg.inv(c2w) @ shaky, np.linalg.inv(smooth) @ jitter, atol=1e-9
    )


def test_three_laps_spread_the_frames_evenly():
    room = build_room(1)
    c2w = lap_trajectory(room.size, 300, 3, 1)
    pos = c2w[:, :3, 3]
    for k in (100, 200):  # each lap starts where the first did
        assert np.linalg.norm(pos[k] - pos[0]) < 0.10
        assert _angle_deg(c2w[:1], c2w[k : k + 1])[0] < 6.0


def test_laps_1_is_the_default_path_and_settings_unchanged(tmp_path):
    cfg = SynthConfig(frames=40, seed=2, shake=0.01)
    room = build_room(2)
    np.testing.assert_array_equal(
        cfg.path(room.size), orbit_trajectory(room.size, 40, 2, 1.0, 0.01)
    )
    out = write_scene(tmp_path / "s", SynthConfig(frames=3, width=32, height=24, seed=2))
    meta = json.loads((out / "synth.json").read_text())
    assert set(meta) == SETTINGS_BEFORE_LAPS
    two = json.loads(
        (write_scene(tmp_path / "l", SynthConfig(frames=40, width=32, height=24, laps=2))
         / "synth.json").read_text()
    )  # fmt: skip
    assert two["laps"] == 2 and "kidnap" not in two


def _depth(folder, i):
    return cv2.imread(str(folder / "results" / f"depth{i:06d}.png"), cv2.IMREAD_UNCHANGED)


def _bytes(folder, name):
    return (folder / "results" / name).read_bytes()


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("kidnap")
    base = dict(frames=10, width=48, height=36, seed=4, depth_noise=0.001)
    gap = dict(kidnap=(3, 6))
    return {
        "plain": write_scene(root / "plain", SynthConfig(**base)),
        "zero": write_scene(root / "zero", SynthConfig(**base, **gap)),
        "other": write_scene(root / "other", SynthConfig(**base, **gap, kidnap_mode="other")),
        "seed5": write_scene(root / "seed5", SynthConfig(**{**base, "seed": 5})),
    }


def test_kidnap_zero_drops_the_depth_of_those_frames_only(scenes):
    plain, zero = scenes["plain"], scenes["zero"]
    for i in range(10):
        if 3 <= i < 6:
            assert not _depth(zero, i).any() and _depth(plain, i).any()
        else:
            assert _bytes(zero, f"depth{i:06d}.png") == _bytes(plain, f"depth{i:06d}.png")
        # colour and labels are the scene's own everywhere
        assert _bytes(zero, f"frame{i:06d}.jpg") == _bytes(plain, f"frame{i:06d}.jpg")
        assert _bytes(zero, f"label{i:06d}.png") == _bytes(plain, f"label{i:06d}.png")
    assert (zero / "traj.txt").read_bytes() == (plain / "traj.txt").read_bytes()
    meta = json.loads((zero / "synth.json").read_text())
    assert meta["kidnap"] == [3, 6] and meta["kidnap_mode"] == "zero"


def test_kidnap_other_shows_the_next_seeds_scene_there(scenes):
    plain, other, seed5 = scenes["plain"], scenes["other"], scenes["seed5"]
    for i in range(10):
        src = seed5 if 3 <= i < 6 else plain
        for name in (f"frame{i:06d}.jpg", f"label{i:06d}.png"):
            assert _bytes(other, name) == _bytes(src, name), name
        if not 3 <= i < 6:  # depth noise is this scene's own draws: equal outside the gap
            assert _bytes(other, f"depth{i:06d}.png") == _bytes(plain, f"depth{i:06d}.png")
        else:  # seed 5's depth up to the noise (std 1 mm)
            d = (_depth(other, i).astype(float) - _depth(seed5, i)) / 6553.5
            assert np.abs(d).mean() < 0.003 and _depth(other, i).any()
            assert _bytes(other, f"frame{i:06d}.jpg") != _bytes(plain, f"frame{i:06d}.jpg")
    assert (other / "traj.txt").read_bytes() == (plain / "traj.txt").read_bytes()
    meta = json.loads((other / "synth.json").read_text())
    assert meta["kidnap_mode"] == "other" and meta["kidnap_seed"] == 5


@pytest.mark.parametrize(
    ("cfg", "message"),
    [
        (dict(kidnap=(0, 5)), "--kidnap 0:5 must be START:END with 0 < START"),
        (dict(kidnap=(5, 5)), "--kidnap 5:5"),
        (dict(kidnap=(5, 101)), "<= --frames"),
        (dict(kidnap=(5, 8), kidnap_mode="black"), "unknown --kidnap-mode 'black'"),
        (dict(laps=0), "--laps must be 1..100"),
        (dict(laps=6), "--laps 6 needs at least 120 frames"),
        (dict(laps=2, speed=2.0), "--speed does not apply with --laps > 1"),
    ],
)
def test_bad_laps_and_kidnap_options_are_one_line_errors(cfg, message):
    with pytest.raises(ConfigError, match=message):
        SynthConfig(frames=100, **cfg).check()


def test_kidnap_syntax(capsys, tmp_path):
    assert parse_frame_range("100:120") == (100, 120)
    for bad in ("100", "a:b", "1:2:3"):
        with pytest.raises(ConfigError, match="--kidnap must be START:END"):
            parse_frame_range(bad)
    from sgtool.cli import main

    old = sys.argv
    sys.argv = ["sgtool", "synth", str(tmp_path / "s"), "--frames", "5", "--kidnap", "3-4"]
    try:
        with pytest.raises(SystemExit) as exc:
            main()
    finally:
        sys.argv = old
    assert exc.value.code == 2
    assert "error: --kidnap must be START:END" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
