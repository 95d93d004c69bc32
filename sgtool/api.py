"""The Python API: everything the CLI does, callable from Python (``examples/`` use it).

Each function here is the library call behind one command; the commands only add progress
bars and tables. Results are the run-folder files of docs/outputs.md.

Example (a tiny synthetic room, SLAM, the Gaussian PLY)::

    from sgtool import api

    scene = api.synth("scene", frames=8, width=160, height=120, seed=0)
    run, metrics = api.run_slam(scene, "run", api.load_config("synthetic"))
    api.export_run(api.open_run(run), "ply")          # run/export/gaussians.ply

Functions:
    open_sequence  a dataset folder as a :class:`~sgtool.data.types.Sequence` (numpy frames).
    load_config    a recipe + ``key=value`` overrides, validated.
    default_recipe the recipe `sgtool slam` picks for a sequence folder.
    synth          write a synthetic RGB-D room (`sgtool synth`).
    run_slam       SLAM over a sequence folder into a run folder (`sgtool slam`).
    open_run       a run folder's map, poses, camera and classifier (read-only).
    render_view    the map rendered at a pose (colour, depth, silhouette, labels).
    evaluate       the full evaluation protocol of a run (`sgtool eval`).
    export_run     Gaussian PLY, point cloud, TSDF mesh or COLMAP model (`sgtool export`).
    extract_mesh   the run's TSDF mesh, made if missing or stale (what `compare` uses).
    align          the transform moving a run into the ground-truth frame.
    compare        reconstruction metrics against a ground-truth mesh (`sgtool compare`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sgtool.data import open_sequence
from sgtool.eval.alignment import run_alignment as align
from sgtool.eval.compare import Comparison
from sgtool.eval.compare import compare_reconstruction as compare
from sgtool.eval.views import View, render_view
from sgtool.export.from_run import ExportResult, export_run
from sgtool.export.from_run import ensure_run_mesh as extract_mesh
from sgtool.run_folder import Run
from sgtool.run_folder import load_run as open_run
from sgtool.slam.run import run_slam

if TYPE_CHECKING:
    from sgtool.config import SlamConfig
    from sgtool.eval.protocol import EvalResult

__all__ = [
    "Comparison",
    "ExportResult",
    "Run",
    "View",
    "align",
    "compare",
    "default_recipe",
    "evaluate",
    "export_run",
    "extract_mesh",
    "load_config",
    "open_run",
    "open_sequence",
    "render_view",
    "run_slam",
    "synth",
]


def load_config(
    recipe: str | Path | None = None, overrides: Iterable[str] = (), device: str = "auto"
) -> SlamConfig:
    """A recipe (name in recipes/ or a .toml path; None = the dataclass defaults, the paper's
    settings; :func:`default_recipe` gives the one `sgtool slam` would pick) with ``--set``
    style overrides (``"tracking.iterations=20"``) and ``device``, validated (ConfigError
    naming the key). The same function `sgtool slam` and `sgtool batch` build configs with."""
    from sgtool.slam.run import build_config

    return build_config(recipe, list(overrides), device=device)


def default_recipe(seq_path: str | Path, fmt: str | None = None) -> str | None:
    """The recipe `sgtool slam SEQ` uses without ``--recipe``
    (:func:`sgtool.recipe_choice.choose_recipe`); None when the folder cannot be opened."""
    from sgtool.slam.run import default_recipe as _default

    return _default(Path(seq_path), fmt)


def synth(
    out: str | Path,
    *,
    frames: int = 100,
    width: int = 320,
    height: int = 240,
    seed: int = 0,
    overwrite: bool = False,
    **options: Any,
) -> Path:
    """Write a synthetic room (colour, depth, labels, poses, GT mesh) to ``out``; returns it.
    ``options``: other :class:`~sgtool.synth.SynthConfig` fields (``depth_noise``, ``novel``,
    ...). Same seed, same bytes."""
    from sgtool.synth import SynthConfig, write_scene

    cfg = SynthConfig(frames=frames, width=width, height=height, seed=seed, **options)
    cfg.check()
    return Path(write_scene(Path(out), cfg, overwrite=overwrite))


def evaluate(
    run_dir: str | Path,
    *,
    write: bool = True,
    progress: Callable[[int, int], None] | None = None,
    **options: Any,
) -> EvalResult:
    """`sgtool eval`: trajectory, image and semantic metrics of a run on its sequence
    (:func:`sgtool.eval.protocol.evaluate_run`; ``options`` as its keywords). With ``write``,
    merges them into RUN/metrics.json and writes RUN/report/."""
    from sgtool.eval.protocol import evaluate_run, write_metrics
    from sgtool.eval.report import write_report

    result = evaluate_run(Path(run_dir), progress=progress, **options)
    if write:
        write_metrics(run_dir, result)
        write_report(run_dir, result)
    return result
