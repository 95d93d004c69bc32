"""State and helpers shared by the CLI commands (the only layer that prints)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import typer
from rich.console import Console

if TYPE_CHECKING:  # torch loads inside the commands that need it (`sgtool --help` stays fast)
    import torch

# soft_wrap: piped output is not wrapped at 80 columns mid-word (tables still fit the width)
console = Console(soft_wrap=True)
err_console = Console(stderr=True, soft_wrap=True)


def recipe_option(panel: str | None = None) -> typer.models.OptionInfo:
    """The ``--recipe`` option of every command that runs SLAM (slam, batch, bench slam)."""
    return typer.Option(
        help="Recipe name (synthetic, tum, replica, scannet, rgbd-vga, ...) or .toml path "
        "(default: chosen from the format, image size and sensor; printed at the start).",
        rich_help_panel=panel,
    )


def set_option(panel: str | None = None) -> typer.models.OptionInfo:
    """The repeatable ``--set key=value`` recipe override of those commands."""
    return typer.Option(
        "--set",
        help="Override a recipe key, e.g. --set tracking.iterations=60 (repeatable).",
        rich_help_panel=panel,
    )


@dataclass
class CliState:
    debug: bool = False
    device: str = "auto"


STATE = CliState()


def resolve_device(name: str | None = None) -> torch.device:
    """:func:`sgtool.device.resolve_device` of ``name``, default the root ``--device``."""
    from sgtool.device import resolve_device as _resolve

    return _resolve(name or STATE.device)


def plural(n: int, word: str) -> str:
    """``plural(1, 'frame') == '1 frame'``, ``plural(3, 'frame') == '3 frames'``."""
    return f"{n} {word}" if n == 1 else f"{n} {word}s"
