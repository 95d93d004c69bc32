"""2D segmentation models: official DINOv2 key names, the authors' layout, the model file."""

from __future__ import annotations

import json

import pytest
import torch

from sgtool.errors import DataError
from sgtool.semantics.models import (
    DinoV2,
    DinoV2Head,
    UNetSeg,
    load_backbone_weights,
    load_model,
    save_model,
)
from sgtool.semantics.models.vit import tokens_to_grid


def official_dinov2_shapes(dim: int, depth: int = 12) -> dict[str, tuple[int, ...]]:
    """The tensors of facebookresearch/dinov2's ``dinov2_vit{s,b}14_pretrain.pth``, written out
    from the official layout (not from sgtool's module)."""
    shapes = {
        "cls_token": (1, 1, dim),
        "pos_embed": (1, 1 + 37 * 37, dim),
        "mask_token": (1, dim),
        "patch_embed.proj.weight": (dim, 3, 14, 14),
        "patch_embed.proj.bias": (dim,),
        "norm.weight": (dim,),
        "norm.bias": (dim,),
    }
    for i in range(depth):
        b = f"blocks.{i}."
        shapes.update(
            {
                b + "norm1.weight": (dim,),
                b + "norm1.bias": (dim,),
                b + "attn.qkv.weight": (3 * dim, dim),
                b + "attn.qkv.bias": (3 * dim,),
                b + "attn.proj.weight": (dim, dim),
                b + "attn.proj.bias": (dim,),
                b + "ls1.gamma": (dim,),
                b + "norm2.weight": (dim,),
                b + "norm2.bias": (dim,),
                b + "mlp.fc1.weight": (4 * dim, dim),
                b + "mlp.fc1.bias": (4 * dim,),
                b + "mlp.fc2.weight": (dim, 4 * dim),
                b + "mlp.fc2.bias": (dim,),
                b + "ls2.gamma": (dim,),
            }
        )
    return shapes


def random_state(shapes: dict[str, tuple[int, ...]], seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(s, generator=g) * 0.02 for k, s in shapes.items()}


@pytest.mark.parametrize(("size", "dim"), [("vits14", 384), ("vitb14", 768)])
def test_backbone_has_the_official_keys_and_shapes(size, dim):
    got = {k: tuple(v.shape) for k, v in DinoV2(size).state_dict().items()}
    assert got == official_dinov2_shapes(dim)
    assert len(got) == 175


def test_official_vits14_file_loads_strictly_and_changes_the_output(tmp_path):
    path = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save(random_state(official_dinov2_shapes(384), seed=3), path)
    model = DinoV2Head(5, size="vits14", input_height=28)
    x = torch.rand(1, 3, 30, 40)
    before = model(x)[0]
    load_backbone_weights(model, path)
    sd = torch.load(path, weights_only=True)
    assert torch.equal(model.backbone.blocks[7].attn.qkv.weight, sd["blocks.7.attn.qkv.weight"])
    after = model(x)[0]
    assert after.shape == (1, 16, 30, 40)
    assert not torch.allclose(before, after)


def test_attention_matches_torch_multihead_attention():
    torch.manual_seed(0)
    blk = DinoV2("vits14").blocks[0].attn
    mha = torch.nn.MultiheadAttention(384, 6, batch_first=True)
    with torch.no_grad():
        mha.in_proj_weight.copy_(blk.qkv.weight)
        mha.in_proj_bias.copy_(blk.qkv.bias)
        mha.out_proj.weight.copy_(blk.proj.weight)
        mha.out_proj.bias.copy_(blk.proj.bias)
    x = torch.randn(2, 17, 384)
    ref, _ = mha(x, x, x, need_weights=False)
    torch.testing.assert_close(blk(x), ref, atol=2e-5, rtol=1e-4)


def test_position_embedding_resampling():
    vit = DinoV2("vits14")
    assert vit.interpolate_pos_embed(37, 37) is vit.pos_embed
    with torch.no_grad():
        vit.pos_embed[:, 1:] = 0.5
        vit.pos_embed[:, 0] = -1.0
    pe = vit.interpolate_pos_embed(4, 6)
    assert pe.shape == (1, 1 + 24, 384)
    torch.testing.assert_close(pe[0, 1:], torch.full((24, 384), 0.5))  # constants stay constant
    assert torch.all(pe[0, 0] == -1.0)  # the class token's embedding is not resampled


def test_tokens_to_grid_layouts():
    tokens = torch.arange(2 * 6 * 3, dtype=torch.float32).reshape(2, 6, 3)  # [B, h*w, D]
    grid = tokens_to_grid(tokens, 2, 3)
    assert grid[1, 2, 1, 0] == tokens[1, 3, 2]  # channel 2 of patch (row 1, col 0)
    raw = tokens_to_grid(tokens, 2, 3, authors_layout=True)
    assert torch.equal(raw, tokens.reshape(2, 3, 2, 3))  # the release's reshape, no transpose
    assert not torch.equal(raw, grid)


def _authors_checkpoint(num_classes: int = 7) -> dict[str, torch.Tensor]:
    state = {f"backbone.{k}": v for k, v in random_state(official_dinov2_shapes(384)).items()}
    g = torch.Generator().manual_seed(1)
    state["segmentation_conv.1.weight"] = torch.randn(16, 384, 3, 3, generator=g) * 0.01
    state["segmentation_conv.1.bias"] = torch.zeros(16)
    state["segmentation_conv.3.weight"] = torch.randn(num_classes, 16, 3, 3, generator=g)
    state["segmentation_conv.3.bias"] = torch.zeros(num_classes)
    return state


def test_authors_checkpoint_loads_with_its_layout(tmp_path):
    state = _authors_checkpoint(7)
    assert len(state) == 179
    path = tmp_path / "semgauss_seg.pth"
    torch.save(state, path)
    model, names, meta = load_model(path)
    assert meta["arch"] == "semgauss-authors"
    assert model.authors_layout and model.size == "vits14" and model.num_classes == 7
    assert names == [f"class_{i}" for i in range(7)]
    assert torch.equal(model.classifier.weight, state["segmentation_conv.3.weight"])
    model.authors_input_size = (28, 42)  # small, to keep the test fast
    emb, logits = model(torch.rand(1, 3, 24, 32))
    assert emb.shape == (1, 16, 24, 32) and logits.shape == (1, 7, 24, 32)


def test_cnn_round_trip_and_size(tmp_path):
    torch.manual_seed(0)
    model = UNetSeg(13)
    assert 0.9e6 < sum(p.numel() for p in model.parameters()) < 1.1e6
    model.eval()
    rgb, depth = torch.rand(2, 3, 45, 61), torch.rand(2, 1, 45, 61) * 3
    emb, logits = model(rgb, depth)
    assert emb.shape == (2, 16, 45, 61) and logits.shape == (2, 13, 45, 61)
    names = [f"c{i}" for i in range(13)]
    path = save_model(tmp_path / "m.pt", model, names, report={"miou_2d": 50.0})
    from sgtool.files import file_mode

    assert path.stat().st_mode & 0o777 == file_mode()  # honours the umask, like every output
    loaded, got_names, meta = load_model(path)
    assert got_names == names and meta["report"] == {"miou_2d": 50.0}
    emb2, logits2 = loaded(rgb, depth)
    assert torch.equal(emb, emb2) and torch.equal(logits, logits2)


def test_dinov2_head_file_stores_only_the_head(tmp_path):
    torch.manual_seed(0)
    model = DinoV2Head(4, input_height=28)
    path = save_model(tmp_path / "head.pt", model, ["a", "b", "c", "d"])
    stored = torch.load(path, weights_only=True)["state_dict"]
    assert sorted(stored) == [
        "segmentation_conv.1.bias",
        "segmentation_conv.1.weight",
        "segmentation_conv.3.bias",
        "segmentation_conv.3.weight",
    ]
    with pytest.raises(DataError, match="--backbone-weights"):
        load_model(path)
    backbone = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save(model.backbone.state_dict(), backbone)
    loaded, _, _ = load_model(path, backbone_weights=backbone)
    x = torch.rand(1, 3, 20, 28)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x)[1], model.eval()(x)[1])


def test_head_trains_while_the_backbone_stays_frozen():
    model = DinoV2Head(3, input_height=28)
    _, logits = model(torch.rand(1, 3, 20, 28))
    logits.sum().backward()
    assert model.segmentation_conv[1].weight.grad is not None
    assert all(p.grad is None for p in model.backbone.parameters())


def test_bad_weight_files_are_one_line_errors(tmp_path):
    model = DinoV2Head(3, input_height=28)
    missing = tmp_path / "nope.pth"
    with pytest.raises(DataError, match="no such file"):
        load_backbone_weights(model, missing)
    good = random_state(official_dinov2_shapes(384))
    path = tmp_path / "w.pth"
    torch.save(good, path)
    truncated = tmp_path / "truncated.pth"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(DataError, match="truncated or corrupt"):
        load_backbone_weights(model, truncated)
    dropped = dict(good)
    del dropped["blocks.3.attn.qkv.weight"]
    torch.save(dropped, path)
    with pytest.raises(DataError, match=r"missing key 'blocks\.3\.attn\.qkv\.weight'"):
        load_backbone_weights(model, path)
    torch.save({**good, "head.weight": torch.zeros(1)}, path)
    with pytest.raises(DataError, match="unexpected key 'head.weight'"):
        load_backbone_weights(model, path)
    bad_shape = dict(good)
    bad_shape["norm.bias"] = torch.zeros(10)
    torch.save(bad_shape, path)
    with pytest.raises(DataError, match=r"'norm\.bias' has shape \(10,\), expected \(384,\)"):
        load_backbone_weights(model, path)
    torch.save(random_state(official_dinov2_shapes(768, depth=1)), path)
    with pytest.raises(DataError, match="vitb14 backbone, but the model needs vits14"):
        load_backbone_weights(model, path)
    torch.save({"arch": "cnn"}, path)
    with pytest.raises(DataError, match="not an sgtool segmentation model"):
        load_model(path)
    for err in (missing, truncated):
        with pytest.raises(DataError) as info:
            load_model(err)
        assert "\n" not in str(info.value) and str(err) in str(info.value)


def test_bench_seg_rows(capsys):
    from typer.testing import CliRunner

    from sgtool.cli import app

    res = CliRunner().invoke(
        app,
        ["bench", "seg", "--json", "--repeats", "1", "--width", "40", "--height", "30",
         "--input-height", "28", "--threads", "1"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    rows = [json.loads(line) for line in res.output.splitlines() if line.startswith("{")]
    assert [r.get("backbone", r["arch"]) for r in rows] == ["cnn", "vits14", "vitb14"]
    assert rows[1]["input"] == [42, 28] and rows[2]["parameters"] > 80e6
    assert all(r["seconds"] > 0 and r["threads"] == 1 for r in rows)


def test_depth_features_are_tilt_not_distance():
    """The log-depth gradient of a surface is the same at any distance (depth x 2 keeps it),
    scales out the resolution (a plane sampled at twice the width gives about the same
    value), and is 0 beside invalid pixels; the validity channel marks depth > 0."""
    from sgtool.semantics.models.heads import depth_features

    def ramp(w: int, h: int, scale: float) -> torch.Tensor:
        # a plane tilted along x: depth = scale * (1 + 0.5 u / w), u in pixels
        u = torch.arange(w, dtype=torch.float64)
        return (scale * (1 + 0.5 * u / w)).expand(1, 1, h, w).clone()

    f1 = depth_features(ramp(40, 8, 1.0), 3.0)
    f2 = depth_features(ramp(40, 8, 2.0), 3.0)
    f3 = depth_features(ramp(80, 16, 1.0), 3.0)
    torch.testing.assert_close(f1[:, 2:], f2[:, 2:])  # distance-free
    torch.testing.assert_close(f1[0, 2, 4, 20], f3[0, 2, 8, 40], rtol=0.02, atol=0)
    assert float(f1[0, 2, 4, 20]) > 0.02 and float(f1[0, 3].abs().max()) < 1e-12  # flat in y
    torch.testing.assert_close(f1[0, 0], ramp(40, 8, 1.0)[0, 0] / 3.0)
    holed = ramp(40, 8, 1.0)
    holed[..., 3, 10] = 0.0
    f = depth_features(holed, 3.0)
    assert f[0, 1, 3, 10] == 0 and f[0, 1].sum() == 40 * 8 - 1
    assert f[0, 2, 3, 9] == 0 and f[0, 2, 3, 11] == 0 and f[0, 3, 2, 10] == 0
