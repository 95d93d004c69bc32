from typer.testing import CliRunner

from sgtool import __version__
from sgtool.cli import app


def test_version_prints_package_version():
    result = CliRunner().invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.output.strip() == f"sgtool {__version__}"


def test_help_lists_commands():
    result = CliRunner().invoke(app, ["--help"])
    assert result.exit_code == 0
    assert "Usage" in result.output


def _commands(typer_app, prefix=""):
    for info in typer_app.registered_commands:
        yield prefix + (info.name or info.callback.__name__), info.callback
    for group in typer_app.registered_groups:
        yield from _commands(group.typer_instance, f"{prefix}{group.name} ")


def test_computing_commands_take_device_after_their_name(tmp_path, monkeypatch):
    """Issue 31: `sgtool slam ... --device cuda` was "No such option: --device"."""
    import inspect

    import pytest
    import torch

    from sgtool.commands.common import STATE

    names = {n: cb for n, cb in _commands(app)}
    for n in ("slam", "eval", "render", "train-seg", "seg", "batch", "bench slam",
              "bench render", "export", "floorplan"):  # fmt: skip
        assert "device" in inspect.signature(names[n]).parameters, n
    assert "device" not in inspect.signature(names["info"]).parameters
    if torch.cuda.is_available():
        pytest.skip("the cuda refusal needs a host without CUDA")
    monkeypatch.setattr(STATE, "device", "auto")
    from sgtool.errors import ConfigError

    res = CliRunner().invoke(app, ["slam", str(tmp_path), "--device", "cuda", "--max-frames", "2"])
    assert isinstance(res.exception, ConfigError)  # `sgtool` maps it to one line, exit 2
    assert "torch sees no CUDA device" in str(res.exception)
    assert STATE.device == "cuda"  # it set the root --device, which every step reads
    res = CliRunner().invoke(app, ["--device", "cuda", "slam", str(tmp_path), "--device", "cpu"])
    assert STATE.device == "cpu"  # the command's own option wins
    assert "CUDA" not in str(res.exception)
