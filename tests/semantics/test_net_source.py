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
    labels, emb = src.targets(dataset_labels, (20, 30), rgb, depth, frame_index=4)
    ref_emb, ref_logits = src.model(rgb.permute(2, 0, 1)[None], depth[None, None])
    assert torch.equal(emb, ref_emb[0].permute(1, 2, 0))
    assert torch.equal(labels, ref_logits[0].argmax(0))  # the dataset labels play no part
    again = src.targets(None, (20, 30), rgb * 0, depth, frame_index=4)
    assert again[0] is labels  # cached per frame index
    # the map's head is the model's 1x1 classifier, frozen
    head = src.make_classifier(10.0)
    assert not any(p.requires_grad for p in head.parameters())
    torch.testing.assert_close(head(emb), ref_logits[0].permute(1, 2, 0), atol=1e-5, rtol=1e-5)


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
    torch.testing.assert_close(ck["classifier"]["weight"], head.weight)  # frozen all along
