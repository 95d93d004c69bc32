"""`sgtool slam SEQ`: semantic Gaussian SLAM over an RGB-D sequence into a run folder."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from sgtool.commands.common import (
    STATE,
    console,
    err_console,
    plural,
    recipe_option,
    resolve_device,
    set_option,
)

PANEL_RUN = "Run"
PANEL_CFG = "Configuration"
PANEL_VIEW = "Live viewer"

SUMMARY_KEYS = (
    ("frames", "frames", "{:d}"),
    ("seconds_per_frame", "s/frame", "{:.2f}"),
    ("num_gaussians", "Gaussians", "{:d}"),
    ("ate_rmse_cm", "ATE RMSE [cm]", "{:.2f}"),
    ("ate_mean_cm", "ATE mean [cm]", "{:.2f}"),
    ("psnr_db", "PSNR [dB]", "{:.2f}"),
    ("ssim", "SSIM", "{:.3f}"),
    ("depth_l1_cm", "depth L1 [cm]", "{:.2f}"),
    ("miou", "mIoU [%]", "{:.2f}"),
    ("peak_rss_mb", "peak RSS [MB]", "{:.0f}"),
)


def build_config(
    recipe: str | None,
    overrides: list[str],
    *,
    semantics: str | None = None,
    max_frames: int | None = None,
    stride: int | None = None,
    seed: int | None = None,
    base: dict | None = None,
):
    """:func:`sgtool.slam.run.build_config` with the root ``--device``."""
    from sgtool.slam.run import build_config as _build

    return _build(
        recipe, overrides, semantics=semantics, max_frames=max_frames, stride=stride, seed=seed,
        base=base, device=STATE.device,
    )  # fmt: skip


def run_slam(
    seq_path: Path,
    out: Path | None,
    cfg,
    *,
    fmt: str | None = None,
    resume: bool = False,
    checkpoint: dict | None = None,
    semantics_explicit: bool = False,
    quiet: bool = False,
    force: bool = False,
    frame_hook: Callable[[Any, Any], None] | None = None,
    profile: bool = False,
    announce: str = "",
) -> tuple[Path, dict[str, Any] | None]:
    """:func:`sgtool.api.run_slam` with a progress bar and the notes printed to stderr.

    ``announce`` (the ``recipe: ...`` line) is printed once the sequence is open and the run
    starts, so an error before that stays the only line.

    ``frame_hook(pipeline, frame_stats)`` is called after every frame (the live viewer);
    ``profile`` synchronises CUDA at every phase boundary so ``timing_s`` is exact there.
    Returns (run folder, public metrics); metrics is None when ``resume`` finds the run
    already finished (and ``force`` is not set): then nothing is rewritten."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from sgtool.api import run_slam as api_run_slam
    from sgtool.slam.metrics import running_ate_cm

    columns = [
        TextColumn("[bold]slam"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
    ]
    resolve_device(cfg.device)  # a user error for cuda without CUDA
    # the bar starts with the first frame: notes and errors before it (a bad --out, a full
    # disk while writing config.toml) print as plain lines
    bar = Progress(*columns, console=err_console, transient=True, disable=quiet)
    task = bar.add_task("slam", total=None, info="")
    running = []  # Progress.stop prints a newline on a plain stderr, started or not

    def on_start(p) -> None:
        if announce and not quiet:
            err_console.print(announce, markup=False, highlight=False)
        bar.update(task, total=len(p), completed=p.next_frame)
        bar.start()
        running.append(True)

    def stop_bar() -> None:
        if running:
            running.clear()
            bar.stop()

    def on_frame(p, st) -> None:
        info = f"{st.seconds:.2f} s/frame  {st.num_gaussians} Gaussians"
        if p.sequence.has_poses:
            a = running_ate_cm(p.poses, p.gt_poses)
            if a is not None:
                info += f"  ATE {a:.2f} cm"
        bar.update(task, completed=p.next_frame, info=info)
        for w in st.warnings:
            bar.console.print(f"warning: {w}", markup=False, highlight=False)
        if frame_hook is not None:
            frame_hook(p, st)
        if p.next_frame >= len(p):
            stop_bar()  # metrics and plots are written without it

    def notify(msg: str) -> None:
        if not quiet:
            err_console.print(msg, markup=False, highlight=False)

    try:
        return api_run_slam(
            seq_path, out, cfg, fmt=fmt, resume=resume, checkpoint=checkpoint,
            semantics_explicit=semantics_explicit, force=force, on_start=on_start,
            on_frame=on_frame, notify=notify, profile=profile,
        )  # fmt: skip
    finally:
        stop_bar()


def print_summary(metrics: dict[str, Any], out: Path, title: str = "sgtool slam") -> None:
    from rich.markup import escape
    from rich.table import Table

    t = Table(title=f"{title}: {out}")
    t.add_column("metric")
    t.add_column("value", justify="right")
    for key, label, fmt in SUMMARY_KEYS:
        v = metrics.get(key)
        if v is None:
            continue
        t.add_row(escape(label), fmt.format(int(v)) if fmt == "{:d}" else fmt.format(v))
    console.print(t)


def print_profile(metrics: dict[str, Any]) -> None:
    """The ``timing_s`` table of a run (``--profile``); on stderr with ``--json``-safe stdout."""
    from sgtool.slam.timing import format_table

    timing = metrics.get("timing_s")
    if not timing:
        err_console.print("note: this run's metrics.json has no timing_s (made before 0.1.0)")
        return
    err_console.print(
        f"time per phase ({metrics.get('frames', 0)} frames):\n"
        + format_table(timing, int(metrics.get("frames", 0))),
        markup=False,
        highlight=False,
    )


def slam(
    seq: Annotated[
        Path, typer.Argument(help="RGB-D sequence folder or recording (any supported format).")
    ],
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", help="Run folder (default runs/<sequence>-<time>).", rich_help_panel=PANEL_RUN
        ),
    ] = None,
    recipe: Annotated[str | None, recipe_option(PANEL_CFG)] = None,
    set_: Annotated[list[str] | None, set_option(PANEL_CFG)] = None,
    semantics: Annotated[
        str | None,
        typer.Option(
            help="gt (dataset labels), none, or net (a 2D model: --seg-model).",
            rich_help_panel=PANEL_CFG,
        ),
    ] = None,
    seg_model: Annotated[
        Path | None,
        typer.Option(
            "--seg-model",
            help="--semantics net: model file from `sgtool train-seg` (docs/segmentation.md).",
            rich_help_panel=PANEL_CFG,
        ),
    ] = None,
    backbone_weights: Annotated[
        Path | None,
        typer.Option(
            "--backbone-weights",
            help="--semantics net with a dinov2-head model: local DINOv2 weights.",
            rich_help_panel=PANEL_CFG,
        ),
    ] = None,
    max_frames: Annotated[
        int | None, typer.Option(help="Process at most N frames.", rich_help_panel=PANEL_CFG)
    ] = None,
    stride: Annotated[
        int | None, typer.Option(help="Use every S-th frame.", rich_help_panel=PANEL_CFG)
    ] = None,
    seed: Annotated[
        int | None, typer.Option(help="Random seed.", rich_help_panel=PANEL_CFG)
    ] = None,
    resume: Annotated[
        bool,
        typer.Option(
            help="Continue the run in --out from its checkpoint.", rich_help_panel=PANEL_RUN
        ),
    ] = False,
    format_: Annotated[
        str | None,
        typer.Option(
            "--format", help="Dataset format (default: detected).", rich_help_panel=PANEL_RUN
        ),
    ] = None,
    json_out: Annotated[
        bool,
        typer.Option(
            "--json", help="Print metrics.json instead of a table.", rich_help_panel=PANEL_RUN
        ),
    ] = False,
    force: Annotated[
        bool,
        typer.Option(
            "--force",
            help="With --resume: redo the outputs of a run that is already finished.",
            rich_help_panel=PANEL_RUN,
        ),
    ] = False,
    profile: Annotated[
        bool,
        typer.Option(
            "--profile",
            help="Print seconds per phase (track/map render, loss, backward, optimiser, ...) at "
            "the end (metrics.json timing_s has them always).",
            rich_help_panel=PANEL_RUN,
        ),
    ] = False,
    view: Annotated[
        bool,
        typer.Option(
            "--view",
            help="Show the map live in a browser (viser); it stays up after the run until Ctrl-C.",
            rich_help_panel=PANEL_VIEW,
        ),
    ] = False,
    host: Annotated[
        str, typer.Option(help="Viewer interface (with --view).", rich_help_panel=PANEL_VIEW)
    ] = "127.0.0.1",
    port: Annotated[
        int, typer.Option(help="Viewer TCP port (with --view).", rich_help_panel=PANEL_VIEW)
    ] = 8080,
    view_every: Annotated[
        int,
        typer.Option(
            help="Redraw the map every N frames (the pose moves every frame).",
            rich_help_panel=PANEL_VIEW,
        ),
    ] = 10,
) -> None:
    """Track and map SEQ into a semantic Gaussian map; writes the run folder (docs/outputs.md)."""
    from sgtool.errors import ConfigError

    overrides = list(set_ or [])
    if seg_model is not None:
        overrides.append(f"semantics.seg_model={str(seg_model.resolve())!r}")
        if semantics is None:
            semantics = "net"
    if backbone_weights is not None:
        overrides.append(f"semantics.backbone_weights={str(backbone_weights.resolve())!r}")
    ck = None
    if force and not resume:
        raise ConfigError("--force only goes with --resume (it redoes a finished run's outputs)")
    if resume:
        if out is None:
            raise ConfigError("--resume needs --out RUN, the run folder to continue")
        from sgtool.run_folder import load_checkpoint_dict

        ck = load_checkpoint_dict(out)
        if recipe is not None:
            err_console.print("note: --resume uses the run's own config; --recipe is ignored")
    recipe, recipe_said = choose_run_recipe(seq, format_, recipe, resume)
    cfg = build_config(
        recipe,
        overrides,
        semantics=semantics,
        max_frames=max_frames,
        stride=stride,
        seed=seed,
        base=ck["config"] if ck else None,
    )
    live = start_live_view(host, port, view_every) if view else None
    try:
        run_dir, metrics = run_slam(
            seq, out, cfg, fmt=format_, resume=resume, checkpoint=ck,
            semantics_explicit=semantics is not None, force=force, frame_hook=live,
            profile=profile, announce=recipe_said,
        )  # fmt: skip
    except BaseException:
        if live is not None:
            live.viewer.stop()
        raise
    if metrics is None:
        try:
            metrics = json.loads((run_dir / "metrics.json").read_text())
        except (OSError, ValueError):
            metrics = {}
        err_console.print(
            f"{run_dir} is already finished ({plural(int(ck['next_frame']), 'frame')}); "
            "nothing was rewritten. Pass --force to redo its outputs.",
            markup=False,
        )
    if json_out:
        console.print_json(json.dumps(metrics))
    else:
        print_summary(metrics, run_dir)
    if profile:
        print_profile(metrics)
    if live is not None:
        linger(live, run_dir)


def choose_run_recipe(
    seq: Path, fmt: str | None, recipe: str | None, resume: bool
) -> tuple[str | None, str]:
    """(recipe to build the config from, the ``recipe: ...`` line saying which and why).

    ``recipe`` when given; with ``resume`` None (the run's own config); else the one
    :func:`sgtool.recipe_choice.choose_recipe` picks for ``seq`` (None, and an empty line, when
    the folder does not open: opening it for the run reports why)."""
    if resume:
        return None, "recipe: the run's own config.toml (--resume)"
    if recipe is not None:
        return recipe, f"recipe: {recipe} (--recipe)"
    from sgtool.recipe_choice import recipe_for_sequence

    choice = recipe_for_sequence(seq, fmt)
    if choice is None:
        return None, ""
    return choice.name, f"recipe: {choice.name} ({choice.reason})"


def start_live_view(host: str, port: int, every: int):
    """Start the viewer for ``--view`` and print its URL; returns the per-frame hook."""
    from sgtool.errors import ConfigError
    from sgtool.viewer.live import LiveView
    from sgtool.viewer.server import MapViewer

    if every < 1:
        raise ConfigError(f"--view-every must be at least 1, got {every}")
    viewer = MapViewer(host, port, title="sgtool slam (live)")
    err_console.print(f"live viewer at {viewer.url}", markup=False, highlight=False)
    return LiveView(viewer, every)


def linger(live, run_dir: Path) -> None:
    """Keep the live viewer up after the run until Ctrl-C (then exit 0: the run is done)."""
    from sgtool.commands.view import serve_forever

    err_console.print(
        f"run finished ({live.updates} viewer redraws, {live.seconds:.2f} s in the viewer); "
        f"the viewer stays at {live.viewer.url} (Ctrl-C to stop; later: sgtool view {run_dir})",
        markup=False,
        highlight=False,
        soft_wrap=True,
    )
    try:
        serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        live.viewer.stop()
    err_console.print("viewer stopped", markup=False)


def register(app: typer.Typer) -> None:
    app.command("slam")(slam)
