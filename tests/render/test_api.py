"""render(): input checks, backend selection, and the `sgtool bench render` command."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

from sgtool.cli import app
from sgtool.errors import ConfigError
from sgtool.geometry.camera import Camera
from sgtool.render import available_backends, render, resolve_backend
from sgtool.render.bench_scene import make_bench_scene
from sgtool.render.projection import project_gaussians

CAM = Camera(12, 8, 10.0, 10.0, 5.5, 3.5)


def _inputs(n=3, f=2):
    g = torch.Generator().manual_seed(0)
    means = torch.rand(n, 3, generator=g) * 0.2 + torch.tensor([0.0, 0.0, 2.0])
    return [means, torch.full((n,), 0.1), torch.rand(n, 3, generator=g), torch.full((n,), 0.5),
            torch.rand(n, f, generator=g), CAM, torch.eye(4)]  # fmt: skip


@pytest.mark.parametrize(
    ("index", "bad", "message"),
    [
        (0, torch.zeros(3, 2), "means must be [N, 3]"),
        (1, torch.zeros(4), "radii must be [3]"),
        (2, torch.zeros(3, 4), "rgb must be [3, 3]"),
        (3, torch.zeros(3, 1), "opacity must be [3]"),
        (4, torch.zeros(2, 5), "features must be [3, F]"),
        (6, torch.eye(3), "w2c must be [4, 4]"),
        (3, torch.zeros(3, dtype=torch.float64), "share one dtype"),
        (5, (12, 8), "camera must be a sgtool Camera"),
    ],
)
def test_render_rejects_bad_inputs(index, bad, message):
    args = _inputs()
    args[index] = bad
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        render(*args, backend="reference")


def test_render_rejects_integer_inputs():
    args = _inputs()
    args[:5] = [a.round().long() for a in args[:5]]
    args[6] = args[6].long()
    with pytest.raises(ValueError, match="floating point"):
        render(*args, backend="reference")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_render_rejects_mixed_devices():
    args = _inputs()
    args[0] = args[0].cuda()
    with pytest.raises(ValueError, match="one device"):
        render(*args, backend="reference")


def test_mixed_devices_message_on_cpu_only_machine():
    # a meta tensor stands in for a second device where there is no GPU
    args = _inputs()
    args[2] = torch.empty(3, 3, device="meta")
    with pytest.raises(ValueError, match="one device"):
        render(*args, backend="reference")


def test_unknown_and_unavailable_backends_are_config_errors():
    with pytest.raises(ConfigError, match="unknown render backend 'fast'"):
        render(*_inputs(), backend="fast")
    assert resolve_backend("auto", "cpu") in ("native", "reference")
    assert {"reference", "dense"} <= set(available_backends())
    if "native" not in available_backends():
        with pytest.raises(ConfigError, match="'native' is not available"):
            render(*_inputs(), backend="native")
    if "gsplat" not in available_backends():
        with pytest.raises(ConfigError, match="'gsplat' is not available"):
            resolve_backend("gsplat", "cpu")


def test_features_none_gives_empty_channel_and_same_colour():
    args = _inputs()
    with_f = render(*args, backend="reference")
    args[4] = None
    without = render(*args, backend="reference")
    assert without.features.shape == (8, 12, 0)
    torch.testing.assert_close(without.rgb, with_f.rgb)
    torch.testing.assert_close(without.depth, with_f.depth)


def test_auto_backend_equals_reference():
    scene = make_bench_scene(40, 30, 400, 3, seed=2)
    auto = render(*scene.inputs())
    ref = render(*scene.inputs(), backend="reference")
    torch.testing.assert_close(auto.rgb, ref.rgb, atol=1e-5, rtol=0)
    torch.testing.assert_close(auto.features, ref.features, atol=1e-5, rtol=0)


def test_bench_scene_is_seeded_and_has_the_promised_screen_sizes():
    a = make_bench_scene(160, 120, 2000, 16, seed=0)
    b = make_bench_scene(160, 120, 2000, 16, seed=0)
    c = make_bench_scene(160, 120, 2000, 16, seed=1)
    assert torch.equal(a.means, b.means) and torch.equal(a.features, b.features)
    assert not torch.equal(a.means, c.means)
    proj = project_gaussians(a.means, a.radii, a.camera, a.w2c)
    sig = proj.sigma[:, 0]
    assert float(sig.min()) >= 0.5 - 1e-4 and float(sig.max()) <= 2.5 + 1e-4
    assert float(proj.depth.min()) >= 1.0 - 1e-4 and float(proj.depth.max()) <= 5.0 + 1e-4
    assert proj.visible.float().mean() > 0.9
    assert a.features.shape == (2000, 16) and a.camera.width == 160


def _bench_json(*args: str) -> list[dict]:
    """Run `sgtool bench render ARGS --json`; its rows."""
    result = CliRunner().invoke(app, ["bench", "render", *args, "--json"])
    assert result.exit_code == 0, result.output
    return [json.loads(line) for line in result.output.strip().splitlines()]


def test_bench_render_cli_prints_one_json_line_per_backend():
    rows = _bench_json("--backend", "reference", "--backend", "dense", "--width", "24",
                       "--height", "16", "--gaussians", "200", "--features", "4",
                       "--repeats", "1")  # fmt: skip
    assert [r["backend"] for r in rows] == ["reference", "dense"]
    for r in rows:
        assert (r["width"], r["height"], r["gaussians"], r["channels"]) == (24, 16, 200, 9)
        assert r["forward_ms"] > 0 and r["backward_ms"] > 0 and r["peak_mb"] >= 0
        assert r["total_ms"] == pytest.approx(r["forward_ms"] + r["backward_ms"], abs=0.02)
    ref, dense = rows
    assert ref["simd"] is None and dense["simd"] is None  # only the native kernel has one
    assert "speedup_vs_reference" not in ref
    assert dense["speedup_vs_reference"] == pytest.approx(
        ref["total_ms"] / dense["total_ms"], rel=0.01, abs=0.06
    )


def test_bench_render_repeats_until_min_seconds():
    (row,) = _bench_json("--backend", "reference", "--width", "16", "--height", "16",
                         "--gaussians", "50", "--features", "2", "--repeats", "2",
                         "--min-seconds", "0.3")  # fmt: skip
    # each run takes well under 0.15 s on this tiny scene, so more than 2 are needed
    assert row["repeats"] > 2
    assert row["repeats"] * row["total_ms"] >= 0.3e3 * 0.5  # medians: allow spread


def test_bench_render_cli_rejects_bad_options():
    result = CliRunner().invoke(app, ["bench", "render", "--gaussians", "-1"])
    assert isinstance(result.exception, ConfigError)
    assert "--gaussians must be at least 0" in str(result.exception)
    result = CliRunner().invoke(app, ["bench", "render", "--backend", "dense"])
    assert isinstance(result.exception, ConfigError)
    result = CliRunner().invoke(app, ["bench", "render", "--backend", "nope"])
    assert isinstance(result.exception, ConfigError)
