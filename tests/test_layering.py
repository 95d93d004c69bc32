"""The package layering docs/architecture.md draws, checked on the source: every ``import`` /
``from ... import`` (top-level or inside a function) of every file under a package is parsed."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "sgtool"

#: package -> sgtool packages it must never import
FORBIDDEN = {
    "slam": ("eval",),
    "eval": ("slam",),
    "metrics": ("slam", "eval", "commands", "cli", "api"),
    "data": ("slam", "eval", "render", "map", "commands", "cli", "api"),
    "render": ("slam", "eval", "commands", "cli", "api"),
    "geometry": ("slam", "eval", "render", "map", "data", "commands", "cli", "api"),
}


def sgtool_imports(path: Path) -> set[str]:
    """The first component after ``sgtool.`` of every absolute sgtool import in ``path``."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
            if node.module == "sgtool":  # from sgtool import slam
                names += [f"sgtool.{a.name}" for a in node.names]
        for name in names:
            parts = name.split(".")
            if parts[0] == "sgtool" and len(parts) > 1:
                found.add(parts[1])
    return found


def test_the_parser_sees_function_level_imports(tmp_path):
    f = tmp_path / "m.py"
    f.write_text(
        "import sgtool.render\nfrom sgtool import slam\n"
        "def g():\n    from sgtool.eval.views import View\n"
    )
    assert sgtool_imports(f) == {"render", "slam", "eval"}


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_does_not_import_upward(package):
    files = sorted((PKG / package).rglob("*.py"))
    assert files, f"no sources under {PKG / package}"
    bad = {
        str(f.relative_to(PKG.parent)): sorted(sgtool_imports(f) & set(FORBIDDEN[package]))
        for f in files
    }
    assert not {k: v for k, v in bad.items() if v}
