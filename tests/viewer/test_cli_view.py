"""`sgtool view` as a user runs it (the real console script in a subprocess): the URL line,
Ctrl-C -> exit 130 without a traceback, and one-line errors with exit 2."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest

from ..export.make_run import corner_run

pytest.importorskip("viser", reason="the viewer needs viser (pip install 'sgtool[viz]')")

SGTOOL = Path(sys.executable).with_name("sgtool")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return corner_run(tmp_path_factory.mktemp("cliview") / "run")[0]


def _one_error_line(code: int, err: str) -> str:
    assert code == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


@pytest.mark.slow
def test_view_serves_the_page_and_ctrl_c_exits_130(run_dir):
    proc = subprocess.Popen(
        [str(SGTOOL), "view", str(run_dir), "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        text=True,
        # a shell's background job (CI may be one) ignores SIGINT, and children inherit that
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        line = proc.stdout.readline()  # printed once the server is up
        assert line.startswith(f"viewing {run_dir} (17,500 Gaussians) at http://127.0.0.1:"), line
        url = line.split(" at ")[1].split()[0]
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with opener.open(url, timeout=20) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert err.strip() == "viewer stopped" and "Traceback" not in err


def test_not_a_run_folder_is_one_line_exit_2(sgtool_cli, tmp_path):
    def view(*args: str) -> str:
        return _one_error_line(*sgtool_cli("view", *args, "--port", "0")[::2])

    line = view(str(tmp_path / "nope"))
    assert str(tmp_path / "nope") in line and "no such run folder" in line
    assert "checkpoint.pt: missing" in view(str(tmp_path))
    line = view(str(tmp_path), "--objects", str(tmp_path / "objects.json"))
    assert "--objects" in line and "no such file" in line
    bad = tmp_path / "bad.json"
    bad.write_text("{oops")
    run = str(corner_run(tmp_path / "run")[0])
    line = view(run, "--objects", str(bad))
    assert str(bad) in line and "not readable JSON" in line
    assert "--max-frustums must be at least 1" in view(run, "--max-frustums", "0")


def test_port_in_use_is_one_line_naming_the_port(sgtool_cli, run_dir):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        code, _, err = sgtool_cli("view", str(run_dir), "--port", str(port))
    line = _one_error_line(code, err)
    assert f"port {port} on 127.0.0.1 is in use" in line and "--port" in line
