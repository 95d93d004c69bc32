"""synth --appearance varied: per-instance colours from one palette shared by all classes."""

from __future__ import annotations

import numpy as np
import pytest

from sgtool.errors import ConfigError
from sgtool.synth import SynthConfig, write_scene
from sgtool.synth.appearance import PALETTE, vary_appearance
from sgtool.synth.objects import instance_of_triangles
from sgtool.synth.scene import CLASS_ID, build_room


def test_each_instance_has_one_palette_colour_and_classes_share_the_palette():
    room = vary_appearance(build_room(3), seed=3)
    inst = instance_of_triangles(room)
    palette = {tuple(c) for c in PALETTE}
    colour_of = {}
    for k in np.unique(inst[inst >= 0]):
        colours = np.unique(room.tri_albedo[inst == k], axis=0)
        assert len(colours) == 1 and tuple(colours[0]) in palette
        colour_of[int(k)] = tuple(colours[0])
    by_class: dict[int, set] = {}
    for k, c in colour_of.items():
        cls = int(room.tri_labels[inst == k][0])
        by_class.setdefault(cls, set()).add(c)
    # the five pictures are not one colour, and a colour is used by more than one class
    assert len(by_class[CLASS_ID["picture"]]) > 1
    users = [sum(c in s for s in by_class.values()) for c in set(colour_of.values())]
    assert max(users) > 1


def test_varied_scene_keeps_geometry_and_labels(tmp_path):
    base = SynthConfig(frames=2, width=64, height=48, seed=5)
    a = write_scene(tmp_path / "a", base)
    b = write_scene(
        tmp_path / "b", SynthConfig(frames=2, width=64, height=48, seed=5, appearance="varied")
    )
    for name in ("label000001.png", "depth000001.png"):
        assert (a / "results" / name).read_bytes() == (b / "results" / name).read_bytes()
    assert (a / "results/frame000001.jpg").read_bytes() != (
        b / "results/frame000001.jpg"
    ).read_bytes()
    with pytest.raises(ConfigError, match="--appearance"):
        SynthConfig(appearance="random").check()
