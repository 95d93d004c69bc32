"""The `sgtool` command line: a thin typer app over the library.

Each command lives in ``sgtool/commands/<name>.py``, exposes ``register(app)`` and is listed in
``COMMAND_MODULES``. What :func:`main` does for every command (new ones get it for free):

- usage errors (unknown option or command, missing argument, ``--frames ten``): typer's usual
  usage message and exit 2, with any typer the ``pyproject.toml`` range allows;
- :class:`~sgtool.errors.SgtoolError`: one ``error: ...`` line on stderr, exit 2
  (``--debug`` shows the traceback instead);
- :class:`OSError` (read-only location, disk full, a file in the way): one
  ``error: PATH: reason`` line, exit 2;
- Ctrl-C: one line (``interrupted``, or the :class:`~sgtool.errors.Interrupted` message a
  command raises, e.g. how to resume) and exit 130, also during start-up imports; a command
  that raises ``SystemExit(130)`` or ``typer.Exit(130)`` ends with 130 too.

How a new command should behave:

- import only typer, rich and the standard library at module level; torch, numpy-heavy library
  modules, open3d, matplotlib ... inside the command function (``sgtool --help`` must not
  import torch: tests/test_cli_errors.py checks);
- report bad input by raising ``SgtoolError`` (one sentence naming the file and the fix), never
  by printing and exiting; let ``KeyboardInterrupt`` propagate (or raise ``Interrupted(line)``);
- write outputs atomically (``sgtool.run_folder.atomic_write_bytes``) so that a failure loses
  nothing already written.
"""

from __future__ import annotations

import os
import signal
import sys

#: set by the SIGINT handler: an exception that follows a Ctrl-C is the Ctrl-C (a C extension
#: being imported turns it into e.g. "ImportError: initialization failed")
_sigint_seen = False
#: non-empty once a command ended with its own SystemExit(130) (its line already printed)
_exit_reported: list[bool] = []


def _on_sigint(signum: int, frame: object) -> None:
    global _sigint_seen
    _sigint_seen = True
    raise KeyboardInterrupt


try:  # the default behaviour (KeyboardInterrupt) plus the flag; only the main thread may
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _on_sigint)
except ValueError:
    pass


def _startup_interrupted() -> None:
    sys.stderr.write("interrupted\n")
    raise SystemExit(130)


try:  # Ctrl-C while the CLI itself loads: the same one line and exit code as later
    import functools
    import importlib
    import logging
    from typing import Annotated, Any

    import typer

    from sgtool import __version__
    from sgtool.commands.common import STATE, err_console
    from sgtool.errors import Interrupted, SgtoolError, os_error_message
except KeyboardInterrupt:
    _startup_interrupted()

COMMAND_MODULES = (
    "demo",
    "synth",
    "info",
    "convert",
    "slam",
    "export",
    "compare",
    "eval",
    "render",
    "bench",
    "train_seg",
    "seg",
    "objects",
    "query",
    "floorplan",
    "batch",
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


def _hide_flag_types() -> None:
    """typer >= 0.2x shows ``<bool>`` beside plain flags (``--json <bool>``) as if they took a
    value; show nothing there, as older typers and click do. A no-op where the hook is absent."""
    opt = getattr(importlib.import_module("typer.core"), "TyperOption", None)
    show = getattr(opt, "display_type_rich", None)
    if show is None or getattr(show, "__sgtool__", False):
        return

    def display_type_rich(self: Any, ctx: Any) -> str | None:
        return None if getattr(self, "is_flag", False) else show(self, ctx)

    display_type_rich.__sgtool__ = True  # type: ignore[attr-defined]
    opt.display_type_rich = display_type_rich


def _guard(callback: Any) -> Any:
    """``callback`` with Ctrl-C turned into :class:`Interrupted` before typer sees it (typer
    maps KeyboardInterrupt to a silent exit 130 or to "Aborted!" and exit 1, by version)."""
    if getattr(callback, "__sgtool_guarded__", False):
        return callback

    @functools.wraps(callback)
    def guarded(*args: Any, **kwargs: Any) -> Any:
        try:
            return callback(*args, **kwargs)
        except SystemExit as exc:
            if exc.code == 130:  # the command said its own line (e.g. `view`)
                _exit_reported.append(True)
            raise
        except KeyboardInterrupt as exc:
            raise Interrupted() from exc
        except (Interrupted, SgtoolError):
            raise
        except Exception as exc:
            if _sigint_seen:  # Ctrl-C that an extension turned into another exception
                raise Interrupted() from exc
            raise

    guarded.__sgtool_guarded__ = True  # type: ignore[attr-defined]
    return guarded


def _guard_commands(typer_app: typer.Typer) -> None:
    """Wrap every registered command callback, in sub-apps (``bench ...``) too."""
    for info in typer_app.registered_commands:
        if info.callback is not None:
            info.callback = _guard(info.callback)
    for group in typer_app.registered_groups:
        if group.typer_instance is not None:
            _guard_commands(group.typer_instance)


#: commands that compute and take ``--device`` after their name too (it also goes before the
#: command, for every command: ``sgtool --device cuda slam ...``)
DEVICE_COMMANDS = frozenset(
    {"slam", "eval", "render", "train-seg", "seg", "batch", "bench", "export", "compare",
     "objects", "floorplan", "demo"}
)  # fmt: skip

_DEVICE_HELP = "auto (cuda if available, else cpu), cpu or cuda (as the root --device)."


def _with_device(callback: Any) -> Any:
    """``callback`` with a ``--device`` option of its own that sets the root ``--device``."""
    import inspect

    if "device" in inspect.signature(callback).parameters:
        return callback

    @functools.wraps(callback)
    def with_device(*args: Any, device: str | None = None, **kwargs: Any) -> Any:
        if device is not None:
            STATE.device = device
        return callback(*args, **kwargs)

    annotation = Annotated[str | None, typer.Option("--device", help=_DEVICE_HELP)]
    sig = inspect.signature(callback)
    param = inspect.Parameter("device", inspect.Parameter.KEYWORD_ONLY, default=None,
                              annotation=annotation)  # fmt: skip
    with_device.__signature__ = sig.replace(  # type: ignore[attr-defined]
        parameters=[*sig.parameters.values(), param]
    )
    with_device.__annotations__ = {**callback.__annotations__, "device": annotation}
    return with_device


def _add_device_options(typer_app: typer.Typer, every: bool = False) -> None:
    """Give the :data:`DEVICE_COMMANDS` (every command of their sub-apps) ``--device``."""
    for info in typer_app.registered_commands:
        name = info.name or (info.callback.__name__ if info.callback else "")
        if info.callback is not None and (every or name in DEVICE_COMMANDS):
            info.callback = _with_device(info.callback)
    for group in typer_app.registered_groups:
        if group.typer_instance is not None:
            _add_device_options(group.typer_instance, every or group.name in DEVICE_COMMANDS)


try:
    for _name in COMMAND_MODULES:
        try:
            _mod = importlib.import_module(f"sgtool.commands.{_name}")
        except ModuleNotFoundError as _exc:  # a command not written yet
            if _exc.name != f"sgtool.commands.{_name}":
                raise
            continue
        _mod.register(app)
    _add_device_options(app)
    _guard_commands(app)
    _hide_flag_types()
except KeyboardInterrupt:
    _startup_interrupted()


def _fail(message: str, code: int) -> None:
    err_console.print(message, markup=False, highlight=False, soft_wrap=True)
    if code == 130 and _sigint_seen:
        # after a real Ctrl-C an extension's shutdown can re-deliver SIGINT and turn exit 130
        # into death by signal (-2, seen with open3d loaded): the finally-blocks have run, so
        # leave without interpreter finalisation
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    sys.exit(code)


def main() -> None:
    """Console-script entry point: run the app; map errors and Ctrl-C to one line + exit code.

    typer runs in standalone mode, so it prints usage errors its usual way (exit 2) and turns
    ``typer.Exit(code)`` into ``sys.exit(code)``; everything else that escapes lands here."""
    try:
        app()
    except SystemExit as exc:
        # typer exits 130 silently on a Ctrl-C outside a command (while it builds the
        # command tree or parses): say the one line there too
        if exc.code == 130 and _sigint_seen and not _exit_reported:
            _fail("interrupted", 130)
        raise
    except Interrupted as exc:
        _fail(str(exc), exc.exit_code)
    except KeyboardInterrupt:  # between parsing and the command (typer's own code)
        _fail("interrupted", 130)
    except SgtoolError as exc:
        if STATE.debug:
            raise
        _fail(f"error: {exc}", exc.exit_code)
    except OSError as exc:
        if STATE.debug:
            raise
        _fail(f"error: {os_error_message(exc)}", 2)


if __name__ == "__main__":
    main()
