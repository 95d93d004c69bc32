"""synth --label-noise: segmenter-like errors, exact labels kept for evaluation."""

from __future__ import annotations

import numpy as np
import pytest

from sgtool.data import open_sequence
from sgtool.errors import ConfigError
from sgtool.metrics.semantic import ConfusionMatrix
from sgtool.synth import SynthConfig, write_scene
from sgtool.synth.label_noise import noisy_labels


def _room_labels() -> np.ndarray:
    lab = np.zeros((120, 160), np.int64)  # floor
    lab[:50] = 1  # wall
    lab[60:100, 20:70] = 3  # bed
    lab[70:110, 100:140] = 6  # chair
    lab[10:30, 120:150] = 10  # picture
    lab[0:3, 0:5] = -1  # void
    return lab


def test_noise_is_seeded_keeps_void_and_confuses_only_seen_classes():
    lab = _room_labels()
    assert np.array_equal(noisy_labels(lab, 0.0, np.random.default_rng(0), 13), lab)
    a = noisy_labels(lab, 0.7, np.random.default_rng([3, 2, 5]), 13, (0, 1, 2))
    b = noisy_labels(lab, 0.7, np.random.default_rng([3, 2, 5]), 13, (0, 1, 2))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, lab)
    assert np.all(a[lab < 0] == -1) and np.all(a[lab >= 0] >= 0)
    assert set(np.unique(a[lab >= 0])) <= set(np.unique(lab[lab >= 0]))


def test_more_noise_means_lower_miou_on_average():
    lab = _room_labels()

    def miou(p: float) -> float:
        cm = ConfusionMatrix(13)
        for k in range(40):
            cm.update(noisy_labels(lab, p, np.random.default_rng([0, 2, k]), 13, (0, 1, 2)), lab)
        return cm.miou()

    values = [miou(p) for p in (0.1, 0.4, 1.0)]
    assert values[0] > values[1] > values[2]
    assert values[0] > 90.0 and values[2] < 85.0


def test_synth_writes_noisy_and_clean_labels(tmp_path):
    clean = write_scene(tmp_path / "clean", SynthConfig(frames=3, width=64, height=48, seed=2))
    noisy = write_scene(
        tmp_path / "noisy", SynthConfig(frames=3, width=64, height=48, seed=2, label_noise=0.6)
    )
    assert not (clean / "clean_labels").exists()
    for i in range(3):
        name = f"label{i:06d}.png"
        exact = (clean / "results" / name).read_bytes()
        assert (noisy / "clean_labels" / name).read_bytes() == exact
        assert (noisy / "results" / f"frame{i:06d}.jpg").read_bytes() == (
            clean / "results" / f"frame{i:06d}.jpg"
        ).read_bytes()
    seq_noisy, seq_clean = open_sequence(noisy), open_sequence(clean)
    differs = 0
    for i in range(3):
        f, g = seq_noisy[i], seq_clean[i]
        assert g.eval_labels is None
        np.testing.assert_array_equal(f.eval_labels, g.labels)
        differs += int((f.labels != g.labels).sum())
    assert differs > 0
    with pytest.raises(ConfigError, match="--label-noise"):
        SynthConfig(label_noise=1.5).check()


@pytest.mark.slow
def test_slam_scores_against_the_clean_labels(tmp_path):
    import json

    from typer.testing import CliRunner

    from sgtool.cli import app

    scene = write_scene(
        tmp_path / "s", SynthConfig(frames=8, width=96, height=72, seed=1, label_noise=0.6)
    )
    run = tmp_path / "run"
    res = CliRunner().invoke(
        app,
        ["slam", str(scene), "--out", str(run), "--recipe", "synthetic",
         "--set", "tracking.iterations=5", "--set", "mapping.iterations=3",
         "--set", "mapping.first_iterations=5", "--set", "eval.every=2"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    metrics = json.loads((run / "metrics.json").read_text())
    # the input labels against the exact ones, on the evaluated frames and valid-depth pixels
    # at the SLAM resolution
    import torch

    from sgtool.slam.frames import prepare_frame

    seq = open_sequence(scene, downscale=0.5)
    cm = ConfusionMatrix(13)
    for i in metrics["eval_frames"]:
        f = prepare_frame(seq[i], i, torch.device("cpu"))
        truth = torch.where(f.depth > 0, f.eval_labels, -1)
        cm.update(f.labels.numpy(), truth.numpy())
    assert metrics["miou_2d_input"] == pytest.approx(cm.miou(), abs=1e-9)
    assert metrics["miou_2d_input"] < 95.0 and 0.0 < metrics["miou"] <= 100.0


def test_noise_strength_replays_what_synth_writes(tmp_path):
    from sgtool.synth.noise_strength import input_mious

    cfg = dict(frames=4, width=96, height=72, seed=4)
    clean = write_scene(tmp_path / "clean", SynthConfig(**cfg))
    noisy = write_scene(tmp_path / "noisy", SynthConfig(**cfg, label_noise=0.7))
    # what the noisy scene's labels score against its exact ones, as slam scores them
    seq = open_sequence(noisy, downscale=0.5)
    cm = ConfusionMatrix(13)
    for i in range(4):
        f = seq[i]
        cm.update(f.labels.clip(0, None), np.where(f.depth_m > 0, f.eval_labels, -1))
    written = cm.miou()
    assert written < 99.0
    # replayed from the clean twin and from the noisy scene itself (its clean_labels/)
    for scene in (clean, noisy):
        got = input_mious(scene, [0.0, 0.7], every=1)
        assert got[0.7] == pytest.approx(written, abs=1e-9)
        assert got[0.0] == pytest.approx(100.0)
