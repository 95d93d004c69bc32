"""`sgtool export [RUN] --format ply|points|mesh|colmap`: write a run's map for other tools."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sgtool.commands.common import console

_MESH = "Mesh (TSDF)"


_SINGULAR = {"vertices": "vertex"}


def count_phrase(n: int, plural_noun: str) -> str:
    """``count_phrase(1, 'views') == '1 view'``, ``count_phrase(2, 'vertices') == '2 vertices'``."""
    if n != 1:
        return f"{n} {plural_noun}"
    default = plural_noun[:-1] if plural_noun.endswith("s") else plural_noun
    return f"1 {_SINGULAR.get(plural_noun, default)}"


def resolve_run_dir(run: Path | None) -> Path:
    """RUN, or the newest run folder under runs/ (and say which one was taken)."""
    from sgtool.run_folder import newest_run

    if run is not None:
        return run
    run = newest_run()
    console.print(f"using the newest run folder: {run}", markup=False)
    return run


def export(
    run: Annotated[
        Path | None, typer.Argument(help="Run folder (default: the newest under runs/).")
    ] = None,
    format: Annotated[  # noqa: A002 - the option's name
        str, typer.Option("--format", "-f", help="ply, points, mesh or colmap.")
    ] = "ply",
    out: Annotated[
        Path | None,
        typer.Option(
            help="Output .ply file (colmap: folder); a folder gets the default name. "
            "Default: RUN/export/."
        ),
    ] = None,
    color: Annotated[str, typer.Option(help="points: colour by rgb or by semantic class.")] = "rgb",
    voxel_size: Annotated[
        float, typer.Option(help="TSDF voxel size, metres.", rich_help_panel=_MESH)
    ] = 0.02,
    trunc: Annotated[
        float | None,
        typer.Option(help="TSDF truncation, metres (default 4 voxels).", rich_help_panel=_MESH),
    ] = None,
    render_scale: Annotated[
        float,
        typer.Option(
            help="Render views at this fraction of the run's resolution.", rich_help_panel=_MESH
        ),
    ] = 1.0,
    backend: Annotated[
        str, typer.Option(help="Render backend for the mesh views.", rich_help_panel=_MESH)
    ] = "auto",
) -> None:
    """Export the map as a Gaussian PLY, a MeshLab point cloud, TSDF meshes or a COLMAP model."""
    from sgtool.commands.common import resolve_device
    from sgtool.export.from_run import check_format, resolve_out
    from sgtool.export.points import COLOR_MODES
    from sgtool.run_folder import load_run

    check_format(format)
    if color not in COLOR_MODES:
        from sgtool.errors import ConfigError

        raise ConfigError(f"unknown --color {color!r}; use one of {', '.join(COLOR_MODES)}")
    run_dir = resolve_run_dir(run)
    loaded = load_run(run_dir)
    target = resolve_out(loaded, format, out)
    result = run_export(
        loaded,
        format,
        target,
        color=color,
        voxel_size=voxel_size,
        trunc=trunc,
        render_scale=render_scale,
        backend=backend,
        device=str(resolve_device()),
    )
    print_export(result)


def print_export(result) -> None:
    """The lines `sgtool export` prints for an :class:`~sgtool.export.from_run.ExportResult`."""
    counts = ", ".join(count_phrase(v, k) for k, v in result.counts.items())
    console.print(f"wrote {result.format} export ({counts}):")
    for p in result.paths:
        console.print(f"  {p}", markup=False, highlight=False)
    for note in result.notes:
        console.print(f"note: {note}", markup=False)


def mesh_progress():
    """A transient progress bar for the mesh views: ``with mesh_progress() as progress:``
    gives the ``progress(i, n)`` callback of :func:`sgtool.api.export_run`."""
    from contextlib import contextmanager

    from rich.progress import Progress

    @contextmanager
    def bar():
        with Progress(console=console, transient=True) as p:
            task = p.add_task("rendering + fusing views", total=None)
            yield lambda i, n: p.update(task, completed=i, total=n)

    return bar()


def run_export(
    loaded,
    fmt: str,
    target: Path,
    *,
    color: str = "rgb",
    voxel_size: float = 0.02,
    trunc: float | None = None,
    render_scale: float = 1.0,
    backend: str = "auto",
    device: str = "cpu",
):
    """:func:`sgtool.api.export_run` with a progress bar for the mesh views."""
    from sgtool.api import export_run

    options = dict(
        color=color, voxel_size=voxel_size, trunc=trunc, render_scale=render_scale,
        backend=backend, device=device,
    )  # fmt: skip
    if fmt != "mesh":
        return export_run(loaded, fmt, target, **options)
    with mesh_progress() as progress:
        return export_run(loaded, fmt, target, progress=progress, **options)


def register(app: typer.Typer) -> None:
    app.command("export")(export)
