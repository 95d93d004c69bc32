"""`sgtool convert REC OUT`: any readable recording or dataset as a generic folder."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def convert_cmd(
    rec: Annotated[
        Path,
        typer.Argument(metavar="REC", help="Recording or dataset (any format sgtool reads)."),
    ],
    out: Annotated[Path, typer.Argument(metavar="OUT", help="Folder to write.")],
    fmt: Annotated[
        str | None, typer.Option("--format", help="Format of REC; default: detected.")
    ] = None,
    start: Annotated[int, typer.Option(help="First source frame.")] = 0,
    stride: Annotated[int, typer.Option(help="Keep every stride-th frame.")] = 1,
    max_frames: Annotated[
        int, typer.Option("--max-frames", help="Write at most this many frames (0 = all).")
    ] = 0,
    downscale: Annotated[
        float, typer.Option(help="Resize frames by this factor (1 = the recording's size).")
    ] = 1.0,
    register_depth: Annotated[
        bool,
        typer.Option(
            "--register-depth/--no-register-depth",
            help="Depth in its own camera's frame (.mkv, .sens): reproject it into the colour "
            "camera, or keep the depth camera's frame and resample colour.",
        ),
    ] = True,
    camera: Annotated[
        str | None, typer.Option(help="TUM intrinsics preset (TUM sources only).")
    ] = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace OUT if it exists (only when complete).")
    ] = False,
) -> None:
    """Write REC as a folder (rgb/, 16-bit depth/, camera.json, timestamps, poses.txt)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from sgtool.commands.common import console, err_console
    from sgtool.data import open_sequence
    from sgtool.data.convert import check_target, convert_sequence
    from sgtool.errors import ConfigError

    if max_frames < 0:
        raise ConfigError(f"--max-frames must be >= 0 (0 = all); got {max_frames}")
    check_target(out, overwrite)  # before reading anything
    stop = None if max_frames == 0 else start + max_frames * stride
    seq = open_sequence(
        rec, fmt, start=start, stop=stop, stride=stride, downscale=downscale, camera=camera,
        register_depth=register_depth,
    )  # fmt: skip
    columns = [TextColumn("[bold]convert"), BarColumn(), MofNCompleteColumn()]
    with Progress(*columns, console=err_console, transient=True) as bar:
        task = bar.add_task("convert", total=len(seq))
        summary = convert_sequence(
            seq, out, overwrite=overwrite, progress=lambda i, n: bar.update(task, completed=i)
        )
    cam = summary["camera"]
    extra = [w for w in ("poses", "labels") if summary[w]]
    console.print(
        f"{summary['frames']} frames of {rec} ({seq.format_name}) -> {out} "
        f"({cam['width']}x{cam['height']}, depth in mm"
        + (", with " + " and ".join(extra) if extra else "")
        + ")",
        markup=False,
        highlight=False,
    )


def register(app: typer.Typer) -> None:
    app.command("convert")(convert_cmd)
