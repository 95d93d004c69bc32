"""train-seg / seg: class weighting, a model that learns, the commands and their outputs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from sgtool.cli import app
from sgtool.data import open_sequence
from sgtool.data.types import ClassInfo, Frame, Sequence
from sgtool.geometry.camera import Camera
from sgtool.metrics.semantic import ConfusionMatrix
from sgtool.semantics.models import load_model
from sgtool.semantics.train import (
    TrainConfig,
    augment_batch,
    class_weights,
    frame_tensors,
    predict,
    split,
    train_segmenter,
)

SGTOOL = Path(sys.executable).with_name("sgtool")


class StripeSequence(Sequence):
    """Frames whose class is a function of colour and depth: left = class 0 (red, 1 m),
    right = class 1 (green, 2 m), a square of class 2 (blue, 1.5 m) moving with the frame."""

    format_name = "test"

    def __init__(self, n: int = 6, w: int = 24, h: int = 16):
        super().__init__(Path("stripes"), Camera(w, h, 20.0, 20.0, w / 2, h / 2))
        self.n, self.w, self.h = n, w, h
        self.classes = ClassInfo(["red", "green", "blue"], [(255, 0, 0), (0, 255, 0), (0, 0, 255)])

    def __len__(self) -> int:
        return self.n

    @property
    def has_labels(self) -> bool:
        return True

    def load(self, i: int) -> Frame:
        rng = np.random.default_rng(i)
        labels = np.zeros((self.h, self.w), np.int64)
        labels[:, self.w // 2 :] = 1
        x0 = 2 + i % (self.w - 8)
        labels[4:10, x0 : x0 + 5] = 2
        colors = np.array([[0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8]], np.float32)
        rgb = colors[labels] + rng.normal(0, 0.05, (self.h, self.w, 3)).astype(np.float32)
        depth = np.array([1.0, 2.0, 1.5], np.float32)[labels]
        labels[0, 0] = -1  # one void pixel, ignored by the loss and the metric
        return Frame(i, float(i), np.clip(rgb, 0, 1), depth, None, labels)


@pytest.fixture
def one_thread():
    # tiny images: one thread avoids OpenMP overhead on a shared 2-core host (results identical)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_class_weights_follow_inverse_sqrt_frequency():
    lab = np.array([0] * 90 + [1] * 10 + [-1] * 5)
    w = class_weights([lab], 3, power=0.5)
    # freq 0.9 and 0.1 -> 0.9^-0.5 : 0.1^-0.5 = 1 : 3, mean 1 over present classes; absent -> 0
    torch.testing.assert_close(w, torch.tensor([0.5, 1.5, 0.0]))
    torch.testing.assert_close(class_weights([lab], 3, power=0.0), torch.tensor([1.0, 1.0, 0.0]))


def test_split_holds_out_every_kth_frame():
    frames = [Frame(i, 0.0, np.zeros((1, 1, 3)), np.zeros((1, 1))) for i in range(20)]
    train, val = split(frames, 10)
    assert [f.index for f in val] == [5, 15]
    assert len(train) == 18
    assert split(frames, 0) == (frames, [])


def test_cnn_learns_a_colour_depth_segmentation(one_thread):
    seq = StripeSequence(n=8)
    cfg = TrainConfig(arch="cnn", epochs=20, batch_size=4, lr=5e-3, val_every=4, seed=0)
    steps = []
    model, report = train_segmenter([seq], cfg, progress=lambda d, t, _i: steps.append((d, t)))
    assert steps[-1] == (40, 40)  # 6 training frames / batch 4 = 2 steps x 20 epochs
    assert report.train_frames == 6 and report.val_frames == 2
    assert report.epochs[-1].train_loss < 0.5 * report.epochs[0].train_loss
    assert report.final_val_miou > 90.0
    # the reported validation mIoU is the one an independent confusion matrix gives
    cm = ConfusionMatrix(3)
    for i in (2, 6):
        cm.update(predict(model, seq[i])[0], seq[i].labels)
    assert cm.miou() == pytest.approx(report.final_val_miou)


def test_augment_batch_flips_consistently_and_changes_only_colour():
    gen = torch.Generator().manual_seed(3)
    rgb = 0.05 + 0.65 * torch.rand(16, 3, 5, 7, generator=gen)  # x 1.4 stays < 1: no clip
    depth = torch.rand(16, 1, 5, 7, generator=gen) + 0.5
    labels = torch.randint(0, 4, (16, 5, 7), generator=gen)
    a_rgb, a_depth, a_lab = augment_batch(rgb, depth, labels, torch.Generator().manual_seed(0))
    b_rgb, _, _ = augment_batch(rgb, depth, labels, torch.Generator().manual_seed(0))
    assert torch.equal(a_rgb, b_rgb)  # seeded
    flipped = [bool(torch.equal(a_depth[i], depth[i].flip(-1))) for i in range(16)]
    assert 2 <= sum(flipped) <= 14  # some frames flipped, some not
    for i in range(16):
        d, lab = (depth[i].flip(-1), labels[i].flip(-1)) if flipped[i] else (depth[i], labels[i])
        assert torch.equal(a_depth[i], d) and torch.equal(a_lab[i], lab)  # depth only flipped
        src = rgb[i].flip(-1) if flipped[i] else rgb[i]
        # each output channel is one input channel times one gain in [0.6, 1.4]
        sources = []
        for c in range(3):
            for k in range(3):
                r = (a_rgb[i, c] / src[k]).flatten()
                if float(r.max() - r.min()) < 1e-5 and 0.6 <= float(r[0]) <= 1.4:
                    sources.append(k)
        assert sorted(sources) == [0, 1, 2]  # a permutation of the channels
    assert not torch.equal(a_rgb, rgb.clamp(0, 1))


def test_dinov2_head_trains_on_cached_backbone_grids(one_thread):
    seq = StripeSequence(n=4, w=28, h=28)
    cfg = TrainConfig(arch="dinov2-head", epochs=2, batch_size=2, val_every=0, input_height=28)
    model, report = train_segmenter([seq], cfg)
    assert report.val_frames == 0 and report.final_val_miou is None
    labels, emb = predict(model, seq[0])
    assert labels.shape == (28, 28) and emb.shape == (28, 28, 16)


@pytest.mark.slow
def test_train_seg_and_seg_commands(tmp_path):
    scene = tmp_path / "scene"
    runner = CliRunner()
    res = runner.invoke(
        app, ["synth", str(scene), "--frames", "6", "--width", "64", "--height", "48"]
    )
    assert res.exit_code == 0, res.output
    model_path = tmp_path / "model.pt"
    res = runner.invoke(
        app,
        ["train-seg", str(scene), "--out", str(model_path), "--epochs", "2",
         "--downscale", "1", "--val-every", "3", "--batch-size", "4"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    report = json.loads(model_path.with_name("model.pt.report.json").read_text())
    assert len(report["epochs"]) == 2 and report["train_frames"] == 4
    for e in report["epochs"]:  # one line per epoch, printed as it ends
        assert f"epoch {e['epoch']:>3}  loss {e['train_loss']:.4f}" in res.output
    out = tmp_path / "seg"
    res = runner.invoke(
        app, ["seg", str(scene), "--model", str(model_path), "--out", str(out), "--downscale", "1"]
    )
    assert res.exit_code == 0, res.output
    model, names, meta = load_model(model_path)
    # the median per-pixel embedding norm over the validation frames goes into the file
    val = [1, 4]  # --val-every 3 holds out index % 3 == 1
    with torch.no_grad():
        emb = [model(*frame_tensors(open_sequence(scene)[i]))[0][0] for i in val]
    norms = torch.cat([e.norm(dim=0).flatten() for e in emb])
    assert meta["embedding_norm"] == pytest.approx(float(norms.median()), rel=1e-5)
    assert report["embedding_norm"] == pytest.approx(meta["embedding_norm"])
    seg_report = json.loads((out / "report.json").read_text())
    assert seg_report["frames"] == 6 and seg_report["classes"] == names
    seq = open_sequence(scene)
    cm = ConfusionMatrix(len(names))
    for i in range(len(seq)):
        stored = cv2.imread(str(out / "labels" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(stored, predict(model, seq[i])[0])
        cm.update(stored.astype(np.int64), seq[i].labels)
        assert (out / "overlay" / f"{i:06d}.png").is_file()
    assert seg_report["miou_2d"] == pytest.approx(cm.miou())
    classes = json.loads((out / "classes.json").read_text())
    assert [c["name"] for c in classes["classes"]] == names


def test_seg_with_a_bad_model_file_is_one_line(tmp_path):
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"not a torch file")
    proc = subprocess.run(
        [str(SGTOOL), "seg", str(tmp_path), "--model", str(bad), "--out", str(tmp_path / "o")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(bad) in lines[0]
    assert "Traceback" not in proc.stderr


def test_validation_on_other_sequences_trains_on_every_frame(one_thread):
    train_seq, val_seq = StripeSequence(n=6), StripeSequence(n=3)
    cfg = TrainConfig(arch="cnn", epochs=2, batch_size=3, val_every=4, seed=0)
    model, report = train_segmenter([train_seq], cfg, val_sequences=[val_seq])
    assert report.train_frames == 6 and report.val_frames == 3  # val_every unused
    assert report.val_sequences == ["stripes"]
    cm = ConfusionMatrix(3)
    for i in range(3):
        cm.update(predict(model, val_seq[i])[0], val_seq[i].labels)
    assert cm.miou() == pytest.approx(report.final_val_miou)
