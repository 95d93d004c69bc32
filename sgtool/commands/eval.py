"""`sgtool eval RUN`: the full evaluation protocol; extends RUN/metrics.json, writes RUN/report/."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sgtool.commands.common import console

_DATA = "Data"
_OUT = "Output"


def eval_cmd(
    run: Annotated[
        Path | None,
        typer.Argument(help="Run folder (`sgtool slam --out`); default: newest in runs/."),
    ] = None,
    seq: Annotated[
        Path | None,
        typer.Option(
            "--seq",
            help="Dataset folder; default: the one recorded in the run.",
            rich_help_panel=_DATA,
        ),
    ] = None,
    format: Annotated[  # noqa: A002 - the option's name
        str | None,
        typer.Option(
            "--format", help="Dataset format; default: the recorded one.", rich_help_panel=_DATA
        ),
    ] = None,
    every: Annotated[
        int, typer.Option(help="Evaluate every k-th processed frame.", rich_help_panel=_DATA)
    ] = 5,
    novel: Annotated[
        bool,
        typer.Option(
            "--novel",
            help="Also evaluate SEQ/novel (`sgtool synth --novel N`).",
            rich_help_panel=_DATA,
        ),
    ] = False,
    lpips_weights: Annotated[
        Path | None,
        typer.Option(
            "--lpips-weights",
            help="Local AlexNet-LPIPS state dict (.pth); else $SGTOOL_LPIPS_WEIGHTS; else n/a.",
            rich_help_panel=_DATA,
        ),
    ] = None,
    backend: Annotated[
        str, typer.Option(help="Render backend: auto, reference, native, gsplat.")
    ] = "auto",
    report: Annotated[
        bool, typer.Option("--report/--no-report", help="Write RUN/report/.", rich_help_panel=_OUT)
    ] = True,
    samples: Annotated[
        int, typer.Option(help="Frames in the report's image grid.", rich_help_panel=_OUT)
    ] = 4,
) -> None:
    """Recompute and extend RUN/metrics.json (trajectory, images, semantics, novel views)."""
    from rich.progress import Progress
    from rich.table import Table

    from sgtool.commands.common import resolve_device
    from sgtool.eval.protocol import evaluate_run, write_metrics
    from sgtool.eval.report import summary_rows, write_report
    from sgtool.run_folder import newest_run

    run_dir = run if run is not None else newest_run()
    device = resolve_device()
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task("rendering", total=None)
        result = evaluate_run(
            run_dir, seq=seq, fmt=format, every=every, novel=novel, lpips_weights=lpips_weights,
            backend=backend, device=device, num_samples=samples,
            progress=lambda i, n: bar.update(task, completed=i, total=n),
        )  # fmt: skip
    mpath = write_metrics(run_dir, result)
    table = Table(title=f"sgtool eval: {run_dir}", show_lines=False)
    table.add_column("section", style="dim")
    table.add_column("metric")
    table.add_column("value", justify="right")
    last = None
    for sec, name, value in summary_rows(result.metrics):
        table.add_row(sec if sec != last else "", name, value)
        last = sec
    console.print(table)
    iou = result.metrics.get("per_class_iou")
    if iou:
        t2 = Table(title="per-class IoU (%), tracked frames")
        t2.add_column("class")
        t2.add_column("IoU", justify="right")
        for k, v in iou.items():
            t2.add_row(k, f"{v:.2f}")
        console.print(t2)
    for w in result.warnings:
        console.print(f"[yellow]warning:[/] {w}")
    console.print(f"metrics: {mpath}")
    if report:
        console.print(f"report: {write_report(run_dir, result)}")


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_cmd)
