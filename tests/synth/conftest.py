"""A small synthetic scene shared by the synth tests (rendered once per session)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def synth_scene(tmp_path_factory):
    from sgtool.synth import SynthConfig, write_scene

    out = tmp_path_factory.mktemp("synth") / "scene"
    return write_scene(out, SynthConfig(frames=30, width=160, height=120, seed=3, novel=2))
