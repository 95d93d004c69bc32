"""`sgtool seg SEQ --model FILE --out DIR`: a segmenter's labels for every frame of a sequence."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def seg_cmd(
    seq: Annotated[Path, typer.Argument(help="Sequence folder (any format sgtool reads).")],
    model: Annotated[Path, typer.Option("--model", help="Model file from `sgtool train-seg`.")],
    out: Annotated[
        Path, typer.Option("--out", help="Output folder (labels/, overlay/, report.json).")
    ],
    backbone_weights: Annotated[
        Path | None,
        typer.Option("--backbone-weights", help="dinov2-head models: the local DINOv2 weights."),
    ] = None,
    downscale: Annotated[
        float, typer.Option("--downscale", help="Resize frames by this factor (as in training).")
    ] = 0.5,
    fmt: Annotated[
        str | None, typer.Option("--format", help="Dataset format; default: detected.")
    ] = None,
) -> None:
    """Predict labels (PNG, the folder format's layout) and overlays; 2D mIoU when GT exists."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from sgtool.commands.common import console
    from sgtool.data import open_sequence
    from sgtool.errors import ConfigError
    from sgtool.semantics.models import load_model
    from sgtool.semantics.seg_outputs import segment_sequence

    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file; give a folder")
    net, names, _ = load_model(model, backbone_weights)
    sequence = open_sequence(seq, fmt, downscale=downscale)
    columns = [TextColumn("[bold]seg"), BarColumn(), MofNCompleteColumn()]
    with Progress(*columns, console=console, transient=True) as bar:
        task = bar.add_task("seg", total=len(sequence))
        report = segment_sequence(
            net, sequence, out, names, lambda done, _n: bar.update(task, completed=done)
        )
    line = f"{report['frames']} frames -> {out}"
    if "miou_2d" in report:
        line += (
            f"; 2D mIoU {report['miou_2d']:.1f} % "
            f"(per-frame mean {report['miou_2d_per_frame']:.1f} %)"
        )
    console.print(line)


def register(app: typer.Typer) -> None:
    app.command("seg")(seg_cmd)
