"""scripts/system-deps.sh and the Makefile: chromium only for `make test` (the browser test),
never for `make demo` (issue 31), libusb for both. The script runs against stub commands."""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _stub(bin_dir: Path, name: str, body: str) -> None:
    p = bin_dir / name
    p.write_text(f"#!/bin/sh\n{body}\n")
    p.chmod(0o755)


def _run(tmp_path: Path, *args: str, libusb: bool) -> tuple[int, list[str]]:
    """Run the script with stub ldconfig / id / apt-get; returns (rc, apt-get install args)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    log = tmp_path / "apt.log"
    log.write_text("")
    _stub(bin_dir, "ldconfig", "echo 'libusb-1.0.so.0 (libc6,x86-64) => /x'" if libusb else ":")
    _stub(bin_dir, "id", "echo 0")
    _stub(bin_dir, "apt-get", f'echo "$@" >> {log}')
    for tool in ("bash", "grep"):  # the script's own tools, nothing else (no chromium)
        path = subprocess.run(["which", tool], capture_output=True, text=True).stdout.strip()
        if not (bin_dir / tool).exists():
            (bin_dir / tool).symlink_to(path)
    env = {"PATH": str(bin_dir), "HOME": str(tmp_path)}
    r = subprocess.run(
        [str(bin_dir / "bash"), str(REPO / "scripts" / "system-deps.sh"), *args],
        env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    installs = [ln for ln in log.read_text().splitlines() if ln.startswith("install")]
    return r.returncode, installs


@pytest.mark.skipif(os.name != "posix", reason="a bash script")
def test_chromium_only_with_browser(tmp_path):
    rc, installs = _run(tmp_path, libusb=True)
    assert rc == 0 and installs == []  # the demo's setup: nothing to install
    rc, installs = _run(tmp_path, "--browser", libusb=True)
    assert rc == 0 and len(installs) == 1
    assert "chromium" in installs[0].split() and "libusb-1.0-0" not in installs[0].split()
    rc, installs = _run(tmp_path, libusb=False)
    assert rc == 0 and installs[0].split()[-1] == "libusb-1.0-0" and "chromium" not in installs[0]
    rc, _ = _run(tmp_path, "--bogus", libusb=True)
    assert rc == 2


def _recipe(makefile: str, target: str) -> list[str]:
    m = re.search(rf"^{re.escape(target)}:[^\n]*\n((?:\t[^\n]*\n)+)", makefile, re.M)
    assert m, target
    return [ln.strip() for ln in m.group(1).splitlines()]


def test_make_test_installs_chromium_and_setup_does_not():
    text = (REPO / "Makefile").read_text()
    setup = _recipe(text, "$(VENV)/.installed")
    assert "bash scripts/system-deps.sh" in setup  # libusb for open3d, for demo and test
    assert not any("--browser" in ln for ln in setup)
    test = _recipe(text, "test")
    assert test[0] == "bash scripts/system-deps.sh --browser"
    assert any("pytest" in ln for ln in test[1:])
    assert not any("--browser" in ln for ln in _recipe(text, "demo"))
