"""--semantics net: a 2D model as the map's semantic source, end to end."""

from __future__ import annotations

import json

import pytest
import torch

from sgtool.errors import ConfigError
from sgtool.semantics import NetSource, make_source
from sgtool.semantics.models import DinoV2Head, UNetSeg, save_model

NAMES13 = [
    "floor", "wall", "ceiling", "bed", "sofa", "table", "chair", "shelf", "cabinet", "lamp",
    "picture", "door", "rug",
]  # fmt: skip


@pytest.fixture
def cnn_file(tmp_path):
    torch.manual_seed(0)
    model = UNetSeg(len(NAMES13)).eval()
    return save_model(tmp_path / "cnn.pt", model, NAMES13)


def test_net_source_gives_the_models_labels_and_embedding(cnn_file):
    src = make_source("net", None, 16, 0, seg_model=str(cnn_file))
    assert isinstance(src, NetSource) and src.class_names == NAMES13 and src.prototypes is None
    g = torch.Generator().manual_seed(1)
    rgb, depth = torch.rand(20, 30, 3, generator=g), torch.rand(20, 30, generator=g) + 1
    dataset_labels = torch.zeros(20, 30, dtype=torch.long)
    # the file has no embedding_norm: the scale is the median |embedding| of the first frame
    first_rgb, first_depth = torch.rand(20, 30, 3, generator=g), torch.rand(20, 30, generator=g)
    first_depth[:5] = 0  # invalid pixels are not counted
    src.calibrate(first_rgb, first_depth, 0)
    first_emb = src.model(first_rgb.permute(2, 0, 1)[None], first_depth[None, None])[0][0]
    scale = float(first_emb.norm(dim=0)[5:].median())
    assert src.embedding_scale == pytest.approx(scale, rel=1e-6) and scale > 0
    labels, emb = src.targets(dataset_labels, (20, 30), rgb, depth, frame_index=4)
    ref_emb, ref_logits = src.model(rgb.permute(2, 0, 1)[None], depth[None, None])
    torch.testing.assert_close(emb * scale, ref_emb[0].permute(1, 2, 0), atol=1e-5, rtol=1e-5)
    assert torch.equal(labels, ref_logits[0].argmax(0))  # the dataset labels play no part
    again = src.targets(None, (20, 30), rgb * 0, depth, frame_index=4)
    assert again[0] is labels  # cached per frame index
    # the map's head is the model's 1x1 classifier with the scale folded in, frozen: the
    # logits of the scaled targets are the model's own
    head = src.make_classifier(10.0)
    assert not any(p.requires_grad for p in head.parameters())
    torch.testing.assert_close(head(emb), ref_logits[0].permute(1, 2, 0), atol=1e-4, rtol=1e-5)


def test_net_source_uses_the_model_files_embedding_norm(tmp_path):
    torch.manual_seed(0)
    path = save_model(tmp_path / "m.pt", UNetSeg(len(NAMES13)).eval(), NAMES13, None, 4.0)
    src = make_source("net", None, 16, 0, seg_model=str(path))
    assert src.embedding_scale == 4.0
    rgb, depth = torch.rand(20, 30, 3), torch.rand(20, 30) + 1
    src.calibrate(rgb, depth, 0)  # the file's value stays
    assert src.embedding_scale == 4.0
    _, emb = src.targets(None, (20, 30), rgb, depth, frame_index=0)
    ref = src.model(rgb.permute(2, 0, 1)[None], depth[None, None])[0][0].permute(1, 2, 0)
    torch.testing.assert_close(emb, ref / 4.0)
    head = src.make_classifier(10.0)
    torch.testing.assert_close(head.weight, src.model.linear_classifier().weight * 4.0)


def test_net_source_refuses_targets_before_calibration(cnn_file):
    src = make_source("net", None, 16, 0, seg_model=str(cnn_file))
    with pytest.raises(RuntimeError, match="calibrate"):
        src.make_classifier(10.0)


def test_tap_sum_linear_classifier_is_exact_on_constant_embeddings():
    torch.manual_seed(0)
    model = DinoV2Head(5, input_height=28)
    emb = torch.randn(16)
    image = emb.view(1, 16, 1, 1).expand(1, 16, 7, 9)
    conv_out = model.classifier(image)[0, :, 3, 4]  # an interior pixel: every tap sees emb
    torch.testing.assert_close(model.linear_classifier()(emb), conv_out, atol=1e-5, rtol=1e-5)


def test_net_source_errors(tmp_path, cnn_file):
    with pytest.raises(ConfigError, match="--seg-model"):
        make_source("net", None, 16, 0)
    with pytest.raises(ConfigError, match="semantics.num_features=16"):
        make_source("net", None, 8, 0, seg_model=str(cnn_file))
    with pytest.raises(ConfigError, match="gt, none or net"):
        make_source("nett", None, 16, 0)


@pytest.mark.slow
@pytest.mark.parametrize("arch", ["cnn", "dinov2-head"])
def test_slam_with_semantics_net_end_to_end(tmp_path, arch):
    from typer.testing import CliRunner

    from sgtool.cli import app
    from sgtool.run_folder import load_checkpoint_dict

    runner = CliRunner()
    scene = tmp_path / "scene"
    res = runner.invoke(app, ["synth", str(scene), "--frames", "10", "--width", "96",
                              "--height", "72", "--seed", "3"])  # fmt: skip
    assert res.exit_code == 0, res.output
    torch.manual_seed(0)
    extra = []
    if arch == "cnn":
        model = UNetSeg(len(NAMES13), widths=(8, 16, 32))
    else:
        model = DinoV2Head(len(NAMES13), input_height=28)
        weights = tmp_path / "dinov2_vits14_pretrain.pth"
        torch.save(model.backbone.state_dict(), weights)  # random weights, official names
        extra = ["--backbone-weights", str(weights)]
    path = save_model(tmp_path / "model.pt", model.eval(), NAMES13)
    run = tmp_path / "run"
    res = runner.invoke(
        app,
        ["slam", str(scene), "--out", str(run), "--recipe", "synthetic", "--seg-model", str(path),
         *extra, "--set", "tracking.iterations=5", "--set", "mapping.iterations=3",
         "--set", "mapping.first_iterations=5"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["semantics"] == "net" and metrics["frames"] == 10
    assert 0.0 < metrics["seg_model_seconds"] < metrics["seconds"]
    # the synthetic scene's own labels share the model's class list, so both are scored
    assert 0.0 <= metrics["miou_2d_input"] <= 100.0 and 0.0 <= metrics["miou"] <= 100.0
    ck = load_checkpoint_dict(run)
    assert ck["class_names"] == NAMES13
    assert ck["config"]["semantics"]["seg_model"] == str(path.resolve())
    head = model.linear_classifier()
    scale = metrics["seg_embedding_scale"]  # the model file has none: the first frame's
    assert scale > 0
    # frozen all along: the model's classifier with the embedding scale folded in
    torch.testing.assert_close(ck["classifier"]["weight"], head.weight * scale)
    torch.testing.assert_close(ck["classifier"]["bias"], head.bias)


def test_net_source_voids_unsure_and_border_pixels_for_mapping_only(cnn_file):
    g = torch.Generator().manual_seed(2)
    rgb, depth = torch.rand(20, 30, 3, generator=g), torch.rand(20, 30, generator=g) + 1
    plain = make_source("net", None, 16, 0, seg_model=str(cnn_file))
    plain.calibrate(rgb, depth)
    labels, emb = plain.targets(None, (20, 30), rgb, depth)
    logits = plain.model(rgb.permute(2, 0, 1)[None], depth[None, None])[1][0]
    conf = logits.softmax(0).max(0).values
    threshold = float(conf.median())  # about half the pixels are below it
    src = make_source("net", None, 16, 0, seg_model=str(cnn_file),
                      net_min_confidence=threshold, net_border_px=2)  # fmt: skip
    src.calibrate(rgb, depth)
    voided, emb2 = src.targets(None, (20, 30), rgb, depth)
    expect = labels.clone()
    expect[conf < threshold] = -1
    expect[:2], expect[-2:], expect[:, :2], expect[:, -2:] = -1, -1, -1, -1
    assert torch.equal(voided, expect) and 0 < int((voided >= 0).sum()) < 20 * 30 // 2
    assert torch.equal(emb2, emb)  # the embedding target (and a new Gaussian's) is unchanged
    assert torch.equal(src.predict(rgb, depth)[0], labels)  # miou_2d_input scores the model
