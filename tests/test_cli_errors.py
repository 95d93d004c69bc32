"""The CLI's error contract for every command (sgtool/cli.py): usage errors exit 2 with typer's
usage message, Ctrl-C exits 130 with one line, OS errors are one `error:` line with exit 2, and
`sgtool --help` stays light (no torch)."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import typer

REPO = Path(__file__).resolve().parents[1]


def _cli(args: list[str], capsys) -> tuple[int, str, str]:
    """Run the console entry point in-process -> (exit code, stdout, stderr)."""
    from sgtool.cli import main

    old = sys.argv
    sys.argv = ["sgtool", *[str(a) for a in args]]
    code = 0
    try:
        main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        sys.argv = old
    out, err = capsys.readouterr()
    return code, out, err


def _lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def _env() -> dict[str, str]:
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, "COLUMNS": "100"}


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["slam", "--bogus"], "--bogus"),
        (["nope"], "nope"),
        (["slam"], "Missing argument"),
        (["synth", "S", "--frames", "ten"], "--frames"),
        (["bench", "render", "--width", "x"], "--width"),
    ],
)
def test_usage_errors_exit_2_with_the_usage_message(capsys, args, needle):
    code, _, err = _cli(args, capsys)
    assert code == 2, err
    assert "Usage: " in err and "Try '" in err and needle in err
    assert "Traceback" not in err


def test_usage_error_from_a_real_process():
    """Through a fresh interpreter (the path a user takes: sys.exit, not SystemExit caught)."""
    r = subprocess.run(
        [sys.executable, "-m", "sgtool", "slam", "--bogus"],
        capture_output=True, text=True, timeout=120, env=_env(), cwd=REPO,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "Usage: " in r.stderr and "--bogus" in r.stderr and "Traceback" not in r.stderr


def test_help_and_version_do_not_import_torch():
    code = (
        "import sys\n"
        "from sgtool.cli import main\n"
        "for argv in (['sgtool', '--help'], ['sgtool', '--version'], ['sgtool', 'slam', '-h']):\n"
        "    sys.argv = argv\n"
        "    try:\n"
        "        main()\n"
        "    except SystemExit:\n"
        "        pass\n"
        "names = ('torch', 'numpy', 'cv2', 'open3d', 'matplotlib')\n"
        "heavy = [m for m in names if m in sys.modules]\n"
        "print('HEAVY', heavy)\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=_env()
    )
    assert r.returncode == 0, r.stderr
    assert "HEAVY []" in r.stdout, r.stdout[-300:]


def _raise(exc: BaseException):
    def f(*args, **kwargs):
        raise exc

    return f


@pytest.mark.parametrize(
    ("target", "args"),
    [
        ("sgtool.synth.write_scene", ["synth", "{tmp}/s"]),
        ("sgtool.run_folder.load_run", ["export", "{tmp}"]),
        ("sgtool.export.meshio.read_mesh", ["compare", "{tmp}", "--gt", "{tmp}/gt.ply"]),
        ("sgtool.data.open_sequence", ["info", "{tmp}"]),
    ],
)
def test_ctrl_c_exits_130_with_one_line(capsys, monkeypatch, tmp_path, target, args):
    mod, name = target.rsplit(".", 1)
    monkeypatch.setattr(__import__(mod, fromlist=[name]), name, _raise(KeyboardInterrupt()))
    code, _, err = _cli([a.format(tmp=tmp_path) for a in args], capsys)
    assert code == 130, err
    assert _lines(err) == ["interrupted"]


@pytest.mark.parametrize("exc", [SystemExit(130), typer.Exit(130)])
def test_a_command_exiting_130_itself_exits_130(capsys, monkeypatch, tmp_path, exc):
    import sgtool.synth

    monkeypatch.setattr(sgtool.synth, "write_scene", _raise(exc))
    code, _, err = _cli(["synth", tmp_path / "s"], capsys)
    assert code == 130 and "Traceback" not in err


@pytest.mark.slow
def test_sigint_to_a_real_process_exits_130_and_writes_nothing(tmp_path):
    """SIGINT while `sgtool synth` loads or renders: exit 130, one line, no OUT folder."""
    out = tmp_path / "s"
    p = subprocess.Popen(
        [sys.executable, "-m", "sgtool", "synth", str(out), "--frames", "100000"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=REPO,
    )  # fmt: skip
    time.sleep(3.0)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert _lines(err) == ["interrupted"], err
    assert not out.exists() and [q.name for q in tmp_path.iterdir()] == []


def test_os_errors_are_one_line_naming_the_path(capsys, tmp_path):
    blocker = tmp_path / "file.txt"
    blocker.write_text("mine\n")
    code, _, err = _cli(["synth", blocker / "scene", "--frames", "2"], capsys)
    assert code == 2 and len(_lines(err)) == 1 and err.startswith("error: "), err
    assert str(blocker) in err and "Traceback" not in err
    assert blocker.read_text() == "mine\n"
    code, _, err = _cli(["synth", blocker, "--frames", "2"], capsys)
    assert code == 2 and len(_lines(err)) == 1 and "is a file" in err, err


def test_os_error_message_names_path_reason_and_fix():
    from sgtool.errors import os_error_message

    msg = os_error_message(OSError(errno.ENOSPC, "No space left on device"), "/data/run")
    assert msg == "/data/run: No space left on device; free some disk space or write elsewhere"
    msg = os_error_message(PermissionError(errno.EACCES, "Permission denied", "/ro/x"))
    assert msg.startswith("/ro/x: Permission denied; choose a writable location")


def test_disk_full_keeps_the_old_file_and_leaves_no_temp(tmp_path, monkeypatch):
    from sgtool import files
    from sgtool.errors import OutputError

    target = tmp_path / "metrics.json"
    target.write_text("old\n")

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(files.os, "fsync", full)
    with pytest.raises(OutputError, match="metrics.json: No space left on device"):
        files.atomic_write_bytes(target, b"new\n")
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_outputs_honour_the_umask(tmp_path):
    from sgtool import files

    old = os.umask(0o022)
    try:
        files.atomic_write_bytes(tmp_path / "a" / "f.txt", b"x")
        d = files.temp_dir(tmp_path, prefix="d")
        assert (tmp_path / "a" / "f.txt").stat().st_mode & 0o777 == 0o644
        assert d.stat().st_mode & 0o777 == 0o755
        os.umask(0o027)
        files.atomic_write_bytes(tmp_path / "g.txt", b"x")
        assert (tmp_path / "g.txt").stat().st_mode & 0o777 == 0o640
    finally:
        os.umask(old)


def test_synth_folder_and_files_honour_the_umask(capsys, tmp_path):
    old = os.umask(0o022)
    try:
        code, _, err = _cli(["synth", tmp_path / "s", "--frames", "2", "--width", "32",
                             "--height", "24"], capsys)  # fmt: skip
    finally:
        os.umask(old)
    assert code == 0, err
    assert (tmp_path / "s").stat().st_mode & 0o777 == 0o755
    modes = {p.stat().st_mode & 0o777 for p in (tmp_path / "s").rglob("*") if p.is_file()}
    assert modes == {0o644}


def test_recipes_folder_holds_the_package_recipes():
    """`cat recipes/synthetic.toml` works from a clone, and it is the packaged file."""
    pkg = REPO / "sgtool" / "recipes"
    names = sorted(p.name for p in pkg.glob("*.toml"))
    assert "synthetic.toml" in names
    for name in names:
        assert (REPO / "recipes" / name).read_text() == (pkg / name).read_text()


def test_compare_gt_messages_name_the_real_problem(capsys, tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("not a mesh\n")
    folder = tmp_path / "scene"
    folder.mkdir()
    (folder / "mesh.ply").write_text("ply\n")
    bad_obj = tmp_path / "bad.obj"
    bad_obj.write_text("garbage\n")
    pred = tmp_path / "pred.ply"
    cases = [
        (notes, "not a mesh file (.txt)"),
        (folder, f"is a folder; give the GT mesh file itself (.ply), e.g. {folder / 'mesh.ply'}"),
        (bad_obj, "Open3D reads no GT mesh from it"),
    ]
    for gt, needle in cases:
        code, out, err = _cli(["compare", pred, "--gt", gt], capsys)
        assert code == 2 and len(_lines(err)) == 1 and err.startswith("error: "), err
        assert needle in err and "Open3D WARNING" not in err + out, err


def test_plural_and_piped_output_do_not_wrap(capsys, tmp_path):
    """`sgtool info` on a long path, piped (capsys is not a terminal): one line, unwrapped."""
    from sgtool.commands.common import plural

    assert (plural(1, "frame"), plural(0, "frame"), plural(2, "view")) == (
        "1 frame", "0 frames", "2 views",
    )  # fmt: skip
    deep = tmp_path / ("a-very-long-folder-name-" * 5) / "nope"
    code, _, err = _cli(["info", deep], capsys)
    assert code == 2 and len(_lines(err)) == 1 and str(deep) in err


def test_export_counts_are_singular_for_one():
    from sgtool.commands.export import count_phrase

    assert [count_phrase(1, "views"), count_phrase(1, "vertices"), count_phrase(2, "views")] == [
        "1 view", "1 vertex", "2 views",
    ]  # fmt: skip


def test_help_shows_no_type_for_plain_flags(capsys):
    code, out, _ = _cli(["info", "--help"], capsys)
    assert code == 0 and "--json" in out and "--check" in out
    assert "<bool>" not in out and "BOOLEAN" not in out


def test_removed_config_key_is_one_line_naming_it(tmp_path, capsys):
    code, out, err = _cli(["slam", tmp_path, "--set", "prune.min_age=2"], capsys)
    assert code == 2 and out == ""
    assert _lines(err) == [
        "error: --set: key 'prune.min_age' was removed (opacity pruning never looked at a "
        "Gaussian's age); delete it"
    ]
