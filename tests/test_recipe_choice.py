"""The recipe a run uses without --recipe (sgtool/recipe_choice.py), and that `sgtool slam`
says which one it uses (issue 31: a SUN3D folder silently got the slow built-in defaults)."""

from __future__ import annotations

import dataclasses

import pytest

from sgtool.config import load_config
from sgtool.recipe_choice import FORMAT_RECIPES, choose_recipe, recipe_for_sequence


@pytest.mark.parametrize(
    ("fmt", "size", "sensor", "want"),
    [
        ("tum", (640, 480), "depth_camera", "tum"),
        ("replica", (1200, 680), "depth_camera", "replica"),
        ("replica_semnerf", (640, 480), "depth_camera", "replica"),
        ("scannet", (640, 480), "depth_camera", "scannet"),
        ("folder", (640, 480), "depth_camera", "rgbd-vga"),  # SUN3D, Kinect, Xtion
        ("folder", (320, 240), "depth_camera", "rgbd-qvga"),
        ("folder", (1280, 720), "depth_camera", "rgbd-hd"),  # RealSense / Azure Kinect HD
        ("azure_mkv", (1920, 1080), "depth_camera", "rgbd-hd"),  # a reader not written yet
        ("folder", (320, 240), "synthetic", "synthetic"),
        ("replica", (1200, 680), "synthetic", "synthetic"),  # `sgtool synth` output wins
    ],
)
def test_choose_recipe_by_format_size_and_sensor(fmt, size, sensor, want):
    assert choose_recipe(fmt, *size, sensor) == want
    load_config(want)  # a shipped recipe that loads


def test_every_chosen_generic_recipe_runs_about_160_px_wide_with_odometry_tracking():
    """The generic RGB-D recipes are the fast robust ones (odometry start, no photometric
    steps), not the dataclass defaults (40 Adam steps a frame at half the source size)."""
    for width, height in ((320, 240), (640, 480), (1280, 720), (1920, 1080)):
        cfg = load_config(choose_recipe("folder", width, height))
        slam_w = round(width * cfg.data.downscale) - 2 * cfg.data.crop
        assert 150 <= slam_w <= 240, (width, slam_w)
        odo_w = width * cfg.tracking.odometry_downscale
        assert 300 <= odo_w <= 480, (width, odo_w)
        t = cfg.tracking
        assert (t.start, t.iterations, t.odometry, t.odometry_method) == (
            "odometry",
            0,
            "previous",
            ["hybrid"],
        )
    slow = load_config(None).tracking
    assert (slow.start, slow.iterations) == ("lowest_loss", 40)


def test_a_kinect_folder_runs_with_the_tum_settings():
    """The same Kinect data in the generic layout must not run 8x slower than in TUM layout:
    rgbd-vga is tum except that it uses a folder's labels when there are any."""
    vga, tum = dataclasses.asdict(load_config("rgbd-vga")), dataclasses.asdict(load_config("tum"))
    assert (vga.pop("semantics")["source"], tum.pop("semantics")["source"]) == ("gt", "none")
    assert vga == tum


def test_format_recipes_exist():
    for recipe in FORMAT_RECIPES.values():
        load_config(recipe)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from sgtool.synth import SynthConfig, write_scene

    path = tmp_path_factory.mktemp("synth") / "s"
    return write_scene(path, SynthConfig(frames=3, width=64, height=48, seed=0))


def test_recipe_for_a_sequence_folder(scene, tmp_path):
    choice = recipe_for_sequence(scene)
    assert choice is not None and choice.name == "synthetic"
    assert "64x48" in choice.reason and "--recipe" in choice.reason
    assert recipe_for_sequence(tmp_path / "missing") is None


def test_sun3d_folder_gets_the_vga_recipe(sun3d_fragment1):
    choice = recipe_for_sequence(sun3d_fragment1)
    assert choice is not None and choice.name == "rgbd-vga"
    assert choice.reason.startswith("chosen for a 640x480 folder sequence")


@pytest.mark.slow
def test_slam_prints_the_recipe_it_uses(sgtool_cli, scene, tmp_path):
    code, out, err = sgtool_cli("slam", scene, "--out", tmp_path / "r", "--max-frames", "2",
                                "--json")  # fmt: skip
    assert code == 0, err
    assert "recipe: synthetic (chosen for a 64x48 sgtool synth scene; --recipe NAME" in err
    assert '"frames": 2' in out
    code, _, err = sgtool_cli("slam", scene, "--out", tmp_path / "r", "--resume", "--force")
    assert code == 0, err
    assert "recipe: the run's own config.toml (--resume)" in err


def test_the_recipe_line_of_an_explicit_recipe_and_of_a_bad_folder(scene, tmp_path):
    from sgtool.commands.slam import choose_run_recipe

    assert choose_run_recipe(scene, None, "tum", False) == ("tum", "recipe: tum (--recipe)")
    assert choose_run_recipe(scene, None, None, False)[0] == "synthetic"
    # a folder that does not open: no line, the run's own error says why
    assert choose_run_recipe(tmp_path / "nope", None, None, False) == (None, "")
