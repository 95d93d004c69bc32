"""The compute device of a config or option: ``auto`` / ``cpu`` / ``cuda[:N]`` -> torch.device.

Library code (``sgtool.api``, ``sgtool.batch``, the commands) resolves devices here, so none of
it reaches up into the CLI layer for it. torch is imported inside the function: importing this
module stays cheap.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from sgtool.errors import ConfigError

if TYPE_CHECKING:
    import torch


def resolve_device(name: str = "auto") -> torch.device:
    """``auto`` -> cuda if torch sees one, else cpu; ``cpu``; ``cuda`` / ``cuda:N``.

    Raises:
        ConfigError: ``cuda`` asked for where torch sees no CUDA device, or an unknown name.
    """
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(
            "--device cuda was asked for but torch sees no CUDA device; use --device cpu"
        )
    if name not in ("cpu",) and not name.startswith("cuda"):
        raise ConfigError(f"unknown device {name!r}; use auto, cpu or cuda")
    return torch.device(name)
