"""`sgtool batch` end to end on a local Ray with 2 CPUs: three tiny sequences, one corrupt.

Skipped (with the reason) where ray is not installed; in CI (``CI`` set) a missing ray fails
instead, since `make setup` installs the ``ray`` extra.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import pytest

from .conftest import FRAMES, set_args


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance (2 CPUs) for the module; `sgtool batch` uses it as it finds it."""
    from sgtool.batch.scheduler import RayMissingError, connect, import_ray

    try:
        import_ray(local=True)  # before any `import ray`: the local instance stays on loopback
    except RayMissingError:
        if os.environ.get("CI"):
            pytest.fail("ray is not installed in CI; `make setup` installs the ray extra")
        pytest.skip("ray is not installed (pip install -e '.[ray]')")

    conn = connect(None, num_cpus=2)
    assert conn.owned and conn.cpus == 2
    yield conn
    conn.close()
    assert not conn.ray.is_initialized()


def _rows(out: Path) -> dict[str, dict[str, str]]:
    with open(out / "summary.csv", newline="") as f:
        return {r["name"]: r for r in csv.DictReader(f)}


@pytest.mark.slow
def test_two_finish_one_fails_exit_1_and_rerun_skips_the_two(
    sgtool_cli, local_ray, tiny_seqs, tmp_path
):
    out = tmp_path / "batch"
    seqs = [str(tiny_seqs[k]) for k in ("a", "b", "broken")]
    args = ["batch", *seqs, "--out", str(out), "--recipe", "synthetic", *set_args(),
            "--cpus-per-run", "1"]  # fmt: skip
    code, stdout, err = sgtool_cli(*args)
    assert code == 1, err
    assert err.strip().splitlines()[-1].startswith("error: 1 of 3 sequences failed")
    assert "Ray: local, 2 CPUs; 3 sequences to run" in stdout

    rows = _rows(out)
    assert list(rows) == ["room", "room-2", "broken", "mean", "median"]
    assert [rows[n]["status"] for n in ("room", "room-2", "broken")] == ["done", "done", "failed"]
    assert rows["broken"]["error"].startswith("slam: cannot read depth image ")
    assert rows["broken"]["frames"] == ""
    metrics = {n: json.loads((out / n / "metrics.json").read_text()) for n in ("room", "room-2")}
    for name, m in metrics.items():
        assert m["frames"] == FRAMES and int(rows[name]["frames"]) == FRAMES
        assert float(rows[name]["ate_rmse_cm"]) == pytest.approx(m["ate_rmse_cm"], rel=1e-5)
        assert (out / name / "checkpoint.pt").is_file()
    ates = [m["ate_rmse_cm"] for m in metrics.values()]
    assert float(rows["mean"]["ate_rmse_cm"]) == pytest.approx(sum(ates) / 2, rel=1e-5)
    assert float(rows["median"]["psnr_db"]) == pytest.approx(
        sum(m["psnr_db"] for m in metrics.values()) / 2, rel=1e-5
    )
    assert "| broken | failed |" in (out / "summary.md").read_text()
    for name in ("room", "room-2", "broken"):  # each task ran with its 1 CPU
        assert "1 torch threads" in (out / "logs" / f"{name}.log").read_text()

    stamps = {n: (out / n / "checkpoint.pt").stat().st_mtime_ns for n in ("room", "room-2")}
    code, stdout, err = sgtool_cli(*args)
    assert code == 1, err
    assert "2 of 3 sequences already finished; skipping them" in stdout
    assert "1 sequences to run" in stdout
    rows = _rows(out)
    assert [rows[n]["status"] for n in ("room", "room-2", "broken")] == [
        "skipped", "skipped", "failed"
    ]  # fmt: skip
    assert int(rows["room"]["frames"]) == FRAMES
    assert {n: (out / n / "checkpoint.pt").stat().st_mtime_ns for n in stamps} == stamps
    assert local_ray.ray.is_initialized()  # the caller's instance is left running
