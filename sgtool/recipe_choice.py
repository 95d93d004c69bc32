"""Which shipped recipe a run uses when ``--recipe`` is not given.

:func:`choose_recipe` is the one rule: a format with its own recipe (:data:`FORMAT_RECIPES`)
gets it; any other format gets the generic recipe for its sensor and source resolution (a real
RGB-D camera at VGA, QVGA or HD size, or exact synthetic depth). Every choice is a shipped
recipe, never the bare dataclass defaults (the paper's 40-step photometric tracking); the
generic RGB-D ones track with Open3D odometry and no photometric refinement (about 8x faster).

A new reader plugs in by its format name: add ``FORMAT_RECIPES[name] = recipe`` when its data
needs a recipe of its own, or nothing, and the sensor and camera size pick the generic one.

Example:
    >>> choose_recipe("folder", 640, 480)
    'rgbd-vga'
    >>> choose_recipe("tum", 640, 480)
    'tum'
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

#: depth_camera: a real RGB-D sensor (Kinect, Xtion, RealSense, Azure Kinect, phone LiDAR),
#: noisy depth with holes; synthetic: rendered, exact depth (`sgtool synth`)
SensorKind = Literal["depth_camera", "synthetic"]

#: formats whose data has a recipe of its own (resolution, crop, depth cut tuned to them)
FORMAT_RECIPES: dict[str, str] = {
    "tum": "tum",
    "replica": "replica",
    "replica_semnerf": "replica",
    "scannet": "scannet",
}

#: generic real RGB-D recipes by source width (each runs SLAM at about 160 px wide)
_DEPTH_CAMERA_BY_WIDTH = ((400, "rgbd-qvga"), (800, "rgbd-vga"))
_DEPTH_CAMERA_LARGE = "rgbd-hd"


def choose_recipe(
    format_name: str, width: int, height: int, sensor: SensorKind = "depth_camera"
) -> str:
    """The shipped recipe for a sequence of ``format_name`` with ``width`` x ``height`` source
    images (pixels) from a ``sensor`` of that kind.

    Synthetic depth gets ``synthetic``; a format in :data:`FORMAT_RECIPES` its own; else a
    depth camera gets ``rgbd-qvga`` (width <= 400), ``rgbd-vga`` (<= 800) or ``rgbd-hd``.
    """
    if sensor == "synthetic":
        return "synthetic"
    if format_name in FORMAT_RECIPES:
        return FORMAT_RECIPES[format_name]
    for max_width, name in _DEPTH_CAMERA_BY_WIDTH:
        if width <= max_width:
            return name
    return _DEPTH_CAMERA_LARGE


@dataclass(frozen=True)
class RecipeChoice:
    """A recipe picked for a sequence and why (the CLI prints both at the start of a run)."""

    name: str
    reason: str


def recipe_for_sequence(seq_path: str | Path, fmt: str | None = None) -> RecipeChoice | None:
    """:func:`choose_recipe` for the sequence folder ``seq_path`` (format detected when
    ``fmt`` is None); None when the folder cannot be opened (opening it again for the run
    reports why, with the fix)."""
    from sgtool.data import open_sequence
    from sgtool.errors import SgtoolError

    seq_path = Path(seq_path)
    sensor: SensorKind = "synthetic" if (seq_path / "synth.json").is_file() else "depth_camera"
    try:
        seq = open_sequence(seq_path, fmt)
    except (SgtoolError, OSError, ValueError):
        return None
    fmt_name = fmt or getattr(seq, "format_name", "") or ""
    w, h = seq.camera.width, seq.camera.height
    name = choose_recipe(fmt_name, w, h, sensor)
    if fmt_name == "rosbag" and seq_path.name.startswith("rgbd_dataset_freiburg"):
        name = "tum"  # TUM RGB-D's own bags: the TUM data in another container
    what = "sgtool synth scene" if sensor == "synthetic" else f"{fmt_name} sequence"
    return RecipeChoice(name, f"chosen for a {w}x{h} {what}; --recipe NAME to change")
