"""The `sgtool` command line: a thin typer app over the library.

Each command lives in ``sgtool/commands/<name>.py`` and exposes ``register(app)``.
All user errors (:class:`sgtool.errors.SgtoolError`) end here as one ``error: ...`` line on
stderr and exit code 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import importlib
import logging
import sys
from typing import Annotated

import typer

from sgtool import __version__
from sgtool.commands.common import STATE, err_console
from sgtool.errors import SgtoolError

COMMAND_MODULES = (
    "demo",
    "synth",
    "info",
    "slam",
    "export",
    "compare",
    "eval",
    "render",
    "bench",
    "view",
)

app = typer.Typer(
    name="sgtool",
    help="Dense semantic SLAM with 3D Gaussian Splatting (SemGauss-SLAM), on CPU and CUDA.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        print(f"sgtool {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks and debug logs.")] = False,
    device: Annotated[
        str, typer.Option("--device", help="auto (cuda if available, else cpu), cpu or cuda.")
    ] = "auto",
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = False,
) -> None:
    STATE.debug = debug
    STATE.device = device
    logging.basicConfig(
        level=logging.DEBUG if debug else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )


for _name in COMMAND_MODULES:
    try:
        _mod = importlib.import_module(f"sgtool.commands.{_name}")
    except ModuleNotFoundError as _exc:  # a command not written yet
        if _exc.name != f"sgtool.commands.{_name}":
            raise
        continue
    _mod.register(app)


def main() -> None:
    """Console-script entry point: run the app, map SgtoolError to exit code 2."""
    try:
        app(standalone_mode=False)
    except SgtoolError as exc:
        if STATE.debug:
            raise
        err_console.print(f"error: {exc}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        err_console.print("interrupted", markup=False)
        sys.exit(130)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except typer.Abort:
        sys.exit(1)
    except Exception as exc:  # click usage errors
        import click

        if isinstance(exc, click.ClickException):
            exc.show()
            sys.exit(exc.exit_code)
        raise


if __name__ == "__main__":
    main()
