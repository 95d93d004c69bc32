"""Docs stay true to the code: every command is documented, README carries the two commands."""

from __future__ import annotations

from pathlib import Path

from sgtool.cli import app

REPO = Path(__file__).resolve().parents[1]


def test_every_command_has_a_section_in_cli_reference():
    text = (REPO / "docs" / "cli.md").read_text()
    names = [c.name for c in app.registered_commands] + [g.name for g in app.registered_groups]
    assert len(names) >= 9
    missing = [n for n in names if f"## `sgtool {n}`" not in text]
    assert not missing, f"docs/cli.md lacks {missing}; run `make docs`"


def test_every_option_of_slam_is_in_cli_reference():
    import click
    import typer.main

    text = (REPO / "docs" / "cli.md").read_text()
    cmd = typer.main.get_command(app).commands["slam"]
    opts = [o for p in cmd.params if isinstance(p, click.Option) for o in p.opts]
    missing = [o for o in opts if f"`{o}" not in text]
    assert not missing, f"docs/cli.md lacks slam options {missing}; run `make docs`"


def test_readme_has_the_two_setup_commands_and_ci_calls_the_test_one():
    readme = (REPO / "README.md").read_text()
    assert "make demo" in readme and "make test" in readme
    assert "make test" in (REPO / ".ci" / "run").read_text()


def test_docs_index_links_exist():
    import re

    index = (REPO / "docs" / "README.md").read_text()
    links = re.findall(r"\]\(([^)]+)\)", index)
    assert links
    for link in links:
        assert (REPO / "docs" / link).exists(), link
