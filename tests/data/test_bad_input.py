"""Bad input: one `error: ...` line on stderr naming the file, exit 2, no traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sgtool.errors import DataError

REPO = Path(__file__).resolve().parents[2]


def test_nonexistent_path(sgtool_cli, one_line_error, tmp_path):
    missing = tmp_path / "nope"
    code, out, err = sgtool_cli("info", missing)
    one_line_error(code, err, str(missing), "does not exist")


@pytest.mark.slow  # a fresh interpreter importing torch: ~3-6 s
def test_nonexistent_path_console_script():
    """The installed console script itself (a real process): exit 2, one line."""
    exe = Path(sys.executable).parent / "sgtool"
    if not exe.exists():
        pytest.skip(f"console script {exe} is not installed")
    r = subprocess.run(
        [str(exe), "info", "/nonexistent"], capture_output=True, text=True, timeout=120
    )
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ")
    assert "/nonexistent" in lines[0] and "Traceback" not in r.stderr


def test_folder_of_no_known_format(sgtool_cli, one_line_error, tmp_path):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "readme.txt").write_text("hi")
    code, _, err = sgtool_cli("info", tmp_path / "junk")
    one_line_error(code, err, "junk", "not a dataset folder", "--format")


@pytest.mark.parametrize(
    ("entries", "fmt", "missing"),
    [
        (("rgb/", "depth/", "poses.txt"), "folder", "camera.json"),  # issue 31
        (("rgb.txt", "rgb/", "depth/"), "tum", "depth.txt"),
        (("color/", "depth/"), "scannet", "intrinsic/"),
        (("camera.json",), "folder", "rgb/ and depth/"),
    ],
)
def test_a_near_miss_names_what_the_nearest_format_lacks(
    sgtool_cli, one_line_error, tmp_path, entries, fmt, missing
):
    root = tmp_path / "seq"
    root.mkdir()
    for e in entries:
        (root / e).mkdir() if e.endswith("/") else (root / e).touch()
    code, _, err = sgtool_cli("info", root)
    one_line_error(code, err, f"the nearest, {fmt}, also needs {missing} "
                   f"(see docs/formats/{fmt}.md); or pass --format")  # fmt: skip
    assert (Path(__file__).parents[2] / "docs" / "formats" / f"{fmt}.md").is_file()


def test_colour_depth_count_mismatch_folder(sgtool_cli, one_line_error, make_folder):
    root, _ = make_folder(3)
    (root / "depth" / "2.png").unlink()
    code, _, err = sgtool_cli("info", root)
    one_line_error(code, err, str(root), "3 colour images but 2 depth images")


def test_colour_depth_count_mismatch_replica(sgtool_cli, one_line_error, make_replica):
    root, _ = make_replica(3)
    (root / "results" / "depth000001.png").unlink()
    code, _, err = sgtool_cli("info", root)
    one_line_error(code, err, "results", "3 colour images but 2 depth images")


def test_unreadable_colour_image(sgtool_cli, one_line_error, make_replica):
    root, _ = make_replica(2)
    bad = root / "results" / "frame000000.jpg"
    bad.write_bytes(b"not a jpeg at all")
    code, _, err = sgtool_cli("info", root)
    one_line_error(code, err, str(bad), "cannot read colour image")


def test_depth_not_16_bit(sgtool_cli, one_line_error, make_folder):
    import cv2

    root, frames = make_folder(2)
    bad = root / "depth" / "0.png"
    cv2.imwrite(str(bad), (frames[0][1] // 20).astype(np.uint8))
    code, _, err = sgtool_cli("info", root)
    one_line_error(code, err, f"depth image {bad} is 8-bit; expected 16-bit PNG")


@pytest.mark.parametrize(
    "line, needle",
    [
        ("1 2 3 oops 5 6 7 8 9 10 11 12 13 14 15 16", "line 2 is malformed"),
        ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0", "line 2 has 15 numbers"),
        ("1 0 0 nan 0 1 0 0 0 0 1 0 0 0 0 1", "line 2 holds non-finite"),
        ("1 0 0 inf 0 1 0 0 0 0 1 0 0 0 0 1", "line 2 holds non-finite"),
    ],
)
def test_bad_pose_lines_replica(sgtool_cli, one_line_error, make_replica, line, needle):
    root, _ = make_replica(3)
    traj = root / "traj.txt"
    rows = traj.read_text().splitlines()
    rows[1] = line
    traj.write_text("\n".join(rows) + "\n")
    code, _, err = sgtool_cli("info", root)
    one_line_error(code, err, str(traj), needle)


def test_bad_groundtruth_line_tum(sgtool_cli, one_line_error, make_tum):
    root, _ = make_tum(3)
    gt = root / "groundtruth.txt"
    rows = gt.read_text().splitlines()
    rows[3] = "1000.01 0.1 nan 1.0 0 0 0 1"
    gt.write_text("\n".join(rows) + "\n")
    code, _, err = sgtool_cli("info", root)
    one_line_error(code, err, str(gt), "non-finite")


def test_bad_pose_file_folder(sgtool_cli, one_line_error, make_folder):
    root, _ = make_folder(2)
    (root / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n1 0 0 x\n")
    code, _, err = sgtool_cli("info", root)
    one_line_error(code, err, "poses.txt line 2 is malformed")


def test_unknown_format_and_camera(sgtool_cli, one_line_error, make_tum):
    root, _ = make_tum(2)
    code, _, err = sgtool_cli("info", root, "--format", "kitti")
    one_line_error(code, err, "unknown format 'kitti'")
    code, _, err = sgtool_cli("info", root, "--camera", "freiburg9")
    one_line_error(code, err, "unknown TUM camera 'freiburg9'")


def test_debug_shows_the_exception(tmp_path):
    """--debug re-raises instead of printing one line (the traceback path)."""
    from sgtool.cli import main

    old = sys.argv
    sys.argv = ["sgtool", "--debug", "info", str(tmp_path / "nope")]
    try:
        with pytest.raises(DataError, match="does not exist"):
            main()
    finally:
        sys.argv = old
        from sgtool.commands.common import STATE

        STATE.debug = False


def test_synth_refuses_existing_folder_and_bad_options(sgtool_cli, one_line_error, tmp_path):
    out = tmp_path / "scene"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    code, _, err = sgtool_cli("synth", out, "--frames", "2")
    one_line_error(code, err, str(out), "--overwrite")
    assert (out / "keep.txt").exists()
    code, _, err = sgtool_cli("synth", tmp_path / "b", "--frames", "0")
    one_line_error(code, err, "--frames must be >= 1")
    code, _, err = sgtool_cli("synth", tmp_path / "c", "--depth-noise", "-1")
    one_line_error(code, err, "--depth-noise")
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()


def test_colour_image_of_another_size_is_an_error_folder(sgtool_cli, one_line_error, make_folder):
    """Like a wrong-size depth image: an error naming the file (the folder format never
    resizes; only ScanNet, whose colour is larger by design, does)."""
    from .conftest import write_rgb

    root, _ = make_folder(3)
    write_rgb(root / "rgb" / "1.png", np.zeros((30, 40, 3), np.uint8))
    code, _, err = sgtool_cli("info", root)
    one_line_error(code, err, str(root / "rgb" / "1.png"), "40x30", "32x24")


def test_label_image_of_another_size_is_an_error_folder(sgtool_cli, one_line_error, make_folder):
    from .conftest import write_png

    root, _ = make_folder(3)
    write_png(root / "labels" / "2.png", np.zeros((12, 16), np.uint8))
    code, _, err = sgtool_cli("info", root)
    one_line_error(code, err, str(root / "labels" / "2.png"), "16x12")


def test_info_check_reads_every_frame(sgtool_cli, one_line_error, make_folder):
    """`info` samples 5 frames; `info --check` reads all and names the first bad one."""
    root, _ = make_folder(9)
    bad = root / "depth" / "3.png"  # not among the 5 sampled frames (0, 2, 4, 6, 8)
    bad.write_bytes(bad.read_bytes()[:40])
    code, out, err = sgtool_cli("info", root)
    assert code == 0, err
    code, _, err = sgtool_cli("info", root, "--check")
    one_line_error(code, err, "1 of 9 frames cannot be read", str(bad))
    # issue 31: bad frames among the sampled ones (0, 4, 8) are all listed too, not the first
    for i in (0, 4, 5, 6, 7, 8):
        f = root / "depth" / f"{i}.png"
        f.write_bytes(f.read_bytes()[:40])
    code, _, err = sgtool_cli("info", root, "--check")
    one_line_error(code, err, "7 of 9 frames cannot be read: frames 0 (0.png), 3 (3.png), "
                   "4 (4.png), 5 (5.png), 6 (6.png) and 2 more; the first: ",
                   str(root / "depth" / "0.png"))  # fmt: skip
    make_folder(9)  # fresh files
    bad.unlink()
    (root / "rgb" / "3.png").unlink()
    (root / "labels" / "3.png").unlink()
    lines = (root / "poses.txt").read_text().splitlines()
    (root / "poses.txt").write_text("\n".join(lines[:3] + lines[4:]) + "\n")
    code, out, err = sgtool_cli("info", root, "--check")
    assert code == 0, err
    assert "check       all 8 frames read" in out


@pytest.mark.parametrize("ext", ["png", "jpg"])
def test_truncated_image_is_one_error_and_nothing_leaks_onto_stderr(tmp_path, capfd, ext):
    """Issue 31: libpng printed "libpng error: Read Error" on the process's stderr (fd 2)
    before the clean error line; a truncated JPEG decoded silently with a grey bottom."""
    import cv2

    from sgtool.data.io import read_depth, read_rgb
    from sgtool.errors import DataError

    img = (np.arange(48 * 64 * 3) % 251).astype(np.uint8).reshape(48, 64, 3)
    whole = tmp_path / f"whole.{ext}"
    cv2.imwrite(str(whole), img)
    assert read_rgb(whole).shape == (48, 64, 3)
    cut = tmp_path / f"cut.{ext}"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size * 2 // 3])
    with pytest.raises(DataError, match=f"cannot read colour image {cut}; the file is truncated"):
        read_rgb(cut)
    if ext == "png":
        depth = tmp_path / "d.png"
        cv2.imwrite(str(depth), np.full((8, 8), 1000, np.uint16))
        np.testing.assert_allclose(read_depth(depth, 1000.0), 1.0)
        depth.write_bytes(depth.read_bytes()[:-20])
        with pytest.raises(DataError, match="truncated"):
            read_depth(depth, 1000.0)
    out, err = capfd.readouterr()
    assert err == "" and out == ""
