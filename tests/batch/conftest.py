"""Tiny synthetic sequences for the batch tests, and a cheap recipe for them."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

#: a cheap slam recipe on top of `synthetic` (3 frames at 32x24 in a few seconds)
CHEAP = (
    "tracking.iterations=6",
    "mapping.iterations=3",
    "mapping.first_iterations=15",
    "device=cpu",
)
FRAMES = 3


def set_args(overrides=CHEAP) -> list[str]:
    return [a for ov in overrides for a in ("--set", ov)]


@pytest.fixture(scope="session")
def tiny_seqs(tmp_path_factory) -> dict[str, Path]:
    """Two good 4-frame scenes, both named ``room`` (in a/ and b/), and ``broken``: a copy of
    one whose last depth PNG is truncated."""
    from sgtool.synth import SynthConfig, write_scene

    root = tmp_path_factory.mktemp("batch_seqs")
    a, b = root / "a" / "room", root / "b" / "room"
    write_scene(a, SynthConfig(frames=FRAMES, width=64, height=48, seed=1))
    write_scene(b, SynthConfig(frames=FRAMES, width=64, height=48, seed=2))
    broken = root / "broken"
    shutil.copytree(a, broken)
    depth = broken / "results" / "depth000002.png"
    depth.write_bytes(depth.read_bytes()[:100])
    return {"a": a, "b": b, "broken": broken}
