"""Shared test fixtures: the real data in $SGTOOL_DATA (default ../shared/data), skipped
cleanly when absent (docs/data.md says where to download it)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("SGTOOL_DATA") or REPO.parent / "shared" / "data")


def shared_data(name: str) -> Path:
    """Path of $SGTOOL_DATA/<name>, or skip the calling test with a reason."""
    path = SHARED_DATA / name
    if not path.exists():
        pytest.skip(
            f"real data {path} is absent: download it as docs/data.md says and set SGTOOL_DATA"
        )
    return path


def run_sgtool(args: list[str], capsys) -> tuple[int, str, str]:
    """Run the real console entry point ``sgtool.cli.main`` (which maps SgtoolError to
    ``error: ...`` and exit 2) with ``args``; returns (exit code, stdout, stderr)."""
    from sgtool.cli import main

    old = sys.argv
    sys.argv = ["sgtool", *args]
    code = 0
    try:
        main()
    except SystemExit as exc:
        code = 0 if exc.code is None else exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv = old
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def sgtool_cli(capsys):
    """``sgtool_cli(*args) -> (exit code, stdout, stderr)``: the console script in-process
    (arguments may be paths; exit-code mapping as in a shell)."""
    return lambda *args: run_sgtool([str(a) for a in args], capsys)


@pytest.fixture
def tum_fr1_xyz() -> Path:
    return shared_data("tum_fr1_xyz")


@pytest.fixture
def replica_office0() -> Path:
    return shared_data("replica_office0")


@pytest.fixture
def sun3d_fragment1() -> Path:
    return shared_data("sun3d_fragment1")


def random_lpips_state(seed: int = 0) -> dict:
    """AlexNet-LPIPS state dict with random weights, in the lpips package's key layout."""
    import torch

    g = torch.Generator().manual_seed(seed)
    shapes = [
        ("net.slice1.0", 64, 3, 11),
        ("net.slice2.3", 192, 64, 5),
        ("net.slice3.6", 384, 192, 3),
        ("net.slice4.8", 256, 384, 3),
        ("net.slice5.10", 256, 256, 3),
    ]
    state = {}
    for i, (p, o, c, k) in enumerate(shapes):
        state[f"{p}.weight"] = torch.randn(o, c, k, k, generator=g) * (2.0 / (c * k * k)) ** 0.5
        state[f"{p}.bias"] = torch.zeros(o)
        state[f"lin{i}.model.1.weight"] = torch.rand(1, o, 1, 1, generator=g)
    return state


@pytest.fixture
def lpips_state():
    """The random-weight LPIPS state builder (eval and metrics tests)."""
    return random_lpips_state
