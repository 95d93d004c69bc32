"""Small option parsers shared by commands (pure Python: no torch at import)."""

from __future__ import annotations

import math

from sgtool.errors import ConfigError


def parse_floats(text: str, n: int, option: str, example: str) -> tuple[float, ...]:
    """``"a,b,c"`` -> n finite floats; anything else is a one-line ConfigError."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        vals = ()
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise ConfigError(
            f"{option} must be {n} comma-separated numbers like {example}; got {text!r}"
        )
    return vals
