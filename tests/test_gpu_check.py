"""scripts/gpu-check.sh: refuses clearly where there is no CUDA device (it runs nothing)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA refusal")
def test_gpu_check_refuses_without_cuda(tmp_path):
    proc = subprocess.run(
        ["bash", str(ROOT / "scripts" / "gpu-check.sh")],
        env={"PATH": "/usr/bin:/bin", "PYTHON": sys.executable, "OUT": str(tmp_path)},
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 3, proc.stderr
    assert "error: no CUDA device" in proc.stderr
    env = (tmp_path / "environment.txt").read_text()
    assert "device available: False" in env
    assert not (tmp_path / "bench.json").exists()


def test_python_dash_m_sgtool_is_the_cli():
    proc = subprocess.run(
        [sys.executable, "-m", "sgtool", "--version"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().startswith("sgtool")
