"""`sgtool view [RUN]`: the run's map, trajectories and objects in a web browser (viser)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

PANEL_SERVER = "Server"


def view(
    run: Annotated[
        Path | None, typer.Argument(help="Run folder (default: the newest under runs/).")
    ] = None,
    host: Annotated[
        str,
        typer.Option(
            help="Interface to listen on; 127.0.0.1 = this machine only, 0.0.0.0 = every "
            "interface (anyone who can reach it sees the map).",
            rich_help_panel=PANEL_SERVER,
        ),
    ] = "127.0.0.1",
    port: Annotated[
        int, typer.Option(help="TCP port (0: any free port).", rich_help_panel=PANEL_SERVER)
    ] = 8080,
    objects: Annotated[
        Path | None,
        typer.Option(help="objects.json with object boxes (default: RUN/objects.json if present)."),
    ] = None,
    max_frustums: Annotated[
        int, typer.Option(help="Draw at most this many camera frustums per trajectory.")
    ] = 60,
) -> None:
    """Serve the map as Gaussian splats in the browser, with semantic colours, a class filter,
    estimated / ground-truth trajectories (click a camera to look through it) and objects."""
    from sgtool.commands.common import console, err_console
    from sgtool.commands.export import resolve_run_dir
    from sgtool.errors import ConfigError
    from sgtool.run_folder import load_run
    from sgtool.viewer.scene import scene_from_run
    from sgtool.viewer.server import MapViewer, check_port_free

    if max_frustums < 1:
        raise ConfigError(f"--max-frustums must be at least 1, got {max_frustums}")
    if objects is not None and not objects.is_file():
        raise ConfigError(f"--objects {objects}: no such file; pass the objects.json to show")
    check_port_free(host, port)  # before loading: a taken port fails fast
    run_dir = resolve_run_dir(run)
    scene = scene_from_run(load_run(run_dir), objects)
    viewer = MapViewer(host, port, max_frustums=max_frustums, title=f"sgtool: {run_dir.name}")
    try:
        viewer.show(scene)
        console.print(
            f"viewing {run_dir} ({len(scene):,} Gaussians) at {viewer.url}  (Ctrl-C to stop)",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )
        serve_forever()
    except KeyboardInterrupt:
        viewer.stop()
        err_console.print("viewer stopped", markup=False)
        raise SystemExit(130) from None
    viewer.stop()


def serve_forever() -> None:
    """Block the main thread (the server runs in its own); Ctrl-C raises KeyboardInterrupt."""
    import time

    while True:
        time.sleep(3600)


def register(app: typer.Typer) -> None:
    app.command("view")(view)
