"""The package layering docs/architecture.md draws, checked on the source: every ``import`` /
``from ... import`` (top-level or inside a function) of every file under a package is parsed."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "sgtool"

CLI = ("commands", "cli")

#: package (or top-level module) -> sgtool packages it must never import
FORBIDDEN = {
    "slam": ("eval", *CLI),
    "eval": ("slam", *CLI),
    "metrics": ("slam", "eval", "api", *CLI),
    "data": ("slam", "eval", "render", "map", "api", *CLI),
    "render": ("slam", "eval", "api", *CLI),
    "geometry": ("slam", "eval", "render", "map", "data", "api", *CLI),
    # library code never reaches up into the CLI layer (issue 31: batch imported build_config
    # and resolve_device from sgtool.commands; they live in slam.run and sgtool.device now)
    "api": CLI,
    "batch": CLI,
    "export": CLI,
    "objects": CLI,
    "floorplan": CLI,
    "semantics": CLI,
    "synth": CLI,
    "viewer": CLI,
    "run_folder": CLI,
    "device": ("config", "api", *CLI),
    "recipe_choice": ("slam", "api", *CLI),
    # config builds the map strategies (config -> map), never the other way round
    "map": ("config", "slam", "eval", "api", *CLI),
    "config": ("slam", "eval", "api", "batch", *CLI),
}


def package_files(name: str) -> list[Path]:
    """The sources of package ``name`` (a folder under sgtool/) or of module ``name``.py."""
    module = PKG / f"{name}.py"
    return [module] if module.is_file() else sorted((PKG / name).rglob("*.py"))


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
    files = package_files(package)
    assert files, f"no sources under {PKG / package}"
    bad = {
        str(f.relative_to(PKG.parent)): sorted(sgtool_imports(f) & set(FORBIDDEN[package]))
        for f in files
    }
    assert not {k: v for k, v in bad.items() if v}


def test_the_rules_catch_the_upward_imports_issue_31_removed(tmp_path):
    """batch -> commands (job.py's build_config / resolve_device) and map -> config
    (densify's DensifyConfig) are what the rules above forbid."""
    job, densify = tmp_path / "job.py", tmp_path / "densify.py"
    job.write_text("def f():\n    from sgtool.commands.common import resolve_device\n")
    densify.write_text("from sgtool.config import DensifyConfig\n")
    assert sgtool_imports(job) & set(FORBIDDEN["batch"]) == {"commands"}
    assert sgtool_imports(densify) & set(FORBIDDEN["map"]) == {"config"}
    assert package_files("api") == [PKG / "api.py"]
