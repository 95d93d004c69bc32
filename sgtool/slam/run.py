"""Run SLAM on a sequence folder into a run folder: the library side of `sgtool slam`.

:func:`run_slam` opens the sequence at the SLAM resolution, runs (or resumes) the pipeline and
writes the run folder (docs/outputs.md). It prints nothing: notes go to ``notify`` (default:
the log) and per-frame progress to ``on_frame``; the CLI adds its progress bar on top.
"""

from __future__ import annotations

import logging
import shlex
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sgtool.config import SlamConfig

log = logging.getLogger(__name__)

#: what `sgtool slam` itself writes into a run folder (a folder holding only these is a run
#: that stopped before its first checkpoint, and may be written into again)
RUN_FILES = frozenset(
    {
        "config.toml",
        "trajectory.txt",
        "trajectory_gt.txt",
        "metrics.json",
        "plots",
        "frames.jsonl",
        "posegraph.json",
        "loops.jsonl",
    }  # fmt: skip
)


def resume_command(seq_path: Path, out: Path, fmt: str | None = None) -> str:
    """The shell command that continues the run in ``out`` (paths quoted for the shell)."""
    extra = f" --format {shlex.quote(fmt)}" if fmt else ""
    return f"sgtool slam {shlex.quote(str(seq_path))} --out {shlex.quote(str(out))}{extra} --resume"


def check_new_run_folder(out: Path) -> None:
    """Refuse an ``--out`` that is a file, holds a run, or holds files that are not a run."""
    from sgtool.errors import ConfigError

    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file, not a folder; pick another --out")
    if (out / "checkpoint.pt").exists():
        raise ConfigError(
            f"{out} already holds a run; pass --resume to continue it or another --out"
        )
    if out.is_dir():
        other = sorted(p.name for p in out.iterdir() if p.name not in RUN_FILES)
        if other:
            raise ConfigError(
                f"--out {out} is not empty and not a run folder (it holds {other[0]}"
                f"{f' and {len(other) - 1} more' if len(other) > 1 else ''}); "
                "pick a new or empty folder"
            )


def default_recipe(seq: Path, fmt: str | None) -> str | None:
    """The recipe a run of ``seq`` uses without ``--recipe``
    (:func:`sgtool.recipe_choice.choose_recipe` of its format, camera size and sensor); None
    only when the folder cannot be opened (opening it for the run reports why)."""
    from sgtool.recipe_choice import recipe_for_sequence

    choice = recipe_for_sequence(seq, fmt)
    return None if choice is None else choice.name


def build_config(
    recipe: str | Path | None,
    overrides: list[str],
    *,
    semantics: str | None = None,
    max_frames: int | None = None,
    stride: int | None = None,
    seed: int | None = None,
    base: dict | None = None,
    device: str = "auto",
) -> SlamConfig:
    """A run's config: the recipe (or a resumed run's stored config ``base``), then the
    ``--set`` ``overrides``, then the dedicated options (``--semantics``, ``--max-frames``,
    ``--stride``, ``--seed``) and ``device`` (unless an override sets ``device=``); validated.

    Raises:
        ConfigError: an unknown recipe or key, or a bad value (one line naming it).
    """
    from sgtool.config import apply_override, load_config, validate

    if base is not None:
        cfg = SlamConfig.from_dict(base, source="checkpoint config")
        for ov in overrides:
            apply_override(cfg, ov)
    else:
        cfg = load_config(None if recipe is None else str(recipe), overrides)
    if semantics is not None:
        cfg.semantics.source = semantics
    if max_frames is not None:
        cfg.data.max_frames = max_frames
    if stride is not None:
        cfg.data.stride = stride
    if seed is not None:
        cfg.seed = seed
    if device != "auto" and not any(o.strip().startswith("device=") for o in overrides):
        cfg.device = device
    validate(cfg)
    return cfg


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def run_slam(
    seq_path: str | Path,
    out: str | Path | None,
    cfg: SlamConfig,
    *,
    fmt: str | None = None,
    resume: bool = False,
    checkpoint: dict | None = None,
    semantics_explicit: bool = False,
    force: bool = False,
    on_start: Callable[[Any], None] | None = None,
    on_frame: Callable[[Any, Any], None] | None = None,
    notify: Callable[[str], None] | None = None,
    profile: bool = False,
) -> tuple[Path, dict[str, Any] | None]:
    """Open the sequence, run the pipeline, write the run folder.

    Args:
        seq_path: the sequence folder (any format of :data:`sgtool.data.FORMATS`).
        out: the run folder; None = ``runs/<sequence>-<time>``. A new run needs it new or
            empty (or holding only what an unfinished run writes before its first checkpoint).
        cfg: the resolved, validated config (:func:`sgtool.config.load_config`).
        fmt: the dataset format; None detects it.
        resume: continue from ``checkpoint`` (the dict of RUN/checkpoint.pt).
        semantics_explicit: ``semantics.source = "gt"`` on a sequence without labels is an
            error (else it falls back to "none" with a note).
        force: with ``resume``, redo the outputs of a finished run.
        on_start: ``on_start(pipeline)`` once before the first frame is processed.
        on_frame: ``on_frame(pipeline, frame_stats)`` after every frame (progress, viewer).
        notify: receives one-line notes and warnings for the user (default: the log).
        profile: synchronise CUDA at every phase boundary so ``timing_s`` is exact there
            (``metrics.json`` has ``timing_s`` either way).

    Returns:
        (run folder, public metrics of metrics.json); metrics is None when ``resume`` finds
        the run already finished (and ``force`` is not set): then nothing is rewritten.

    Raises:
        ConfigError, DataError: bad options or data (one line naming the fix).
        Interrupted: Ctrl-C; the checkpoint is saved and the message says how to resume.
    """
    from sgtool.device import resolve_device
    from sgtool.errors import ConfigError, DataError, Interrupted, SgtoolError
    from sgtool.slam.frames import open_slam_sequence
    from sgtool.slam.metrics import run_metrics
    from sgtool.slam.outputs import write_config, write_outputs
    from sgtool.slam.pipeline import SlamPipeline

    say = notify or log.warning
    seq_path = Path(seq_path)
    resolve_device(cfg.device)
    seq = open_slam_sequence(seq_path, fmt, cfg.data)
    if cfg.semantics.source == "gt" and not seq.class_names:
        if semantics_explicit:
            raise ConfigError(f"{seq_path} has no semantic labels; use --semantics none")
        cfg.semantics.source = "none"
        say(f"note: {seq_path} has no labels; running with --semantics none")
    if out is None:
        out = Path("runs") / f"{seq.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out = Path(out)
    if not resume:
        check_new_run_folder(out)
    pipe = SlamPipeline(
        cfg, seq, sequence_format=fmt or getattr(seq, "format_name", ""), profile=profile
    )
    if checkpoint is not None:
        if checkpoint.get("sequence", {}).get("path") not in (None, str(seq.path)):
            say(f"note: resuming a run made on {checkpoint['sequence']['path']} with {seq.path}")
        pipe.load_checkpoint(checkpoint)
        if not force and pipe.next_frame >= len(pipe) and (out / "metrics.json").is_file():
            return out, None  # finished: nothing to redo (the caller says so)
    for w in seq.warnings:
        say(f"warning: {w}")
    write_config(out, pipe)
    if on_start is not None:
        on_start(pipe)
    try:
        pipe.run(out, on_frame=on_frame)
    except KeyboardInterrupt as exc:
        raise Interrupted(
            f"interrupted after {_plural(pipe.next_frame, 'frame')}; checkpoint saved. "
            f"Continue with: {resume_command(seq_path, out, fmt)}"
        ) from exc
    except SgtoolError as exc:  # e.g. a corrupt frame: say what is kept and how to go on
        if pipe.next_frame == 0 or not (out / "checkpoint.pt").is_file():
            raise
        raise type(exc)(
            f"{exc} (the checkpoint in {out} keeps frames 0-{pipe.next_frame - 1}; "
            f"`sgtool info --check {shlex.quote(str(seq_path))}` finds every bad frame; "
            f"after fixing them continue with: {resume_command(seq_path, out, fmt)})"
        ) from exc
    if not pipe.initialised:
        raise DataError(f"{seq_path}: no frame has valid depth; check the depth images")
    metrics = write_outputs(out, pipe, run_metrics(pipe))
    return out, metrics
