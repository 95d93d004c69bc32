"""Shared test fixtures: the real data in $SGTOOL_DATA (default ../shared/data), skipped
cleanly when absent (docs/data.md says where to download it)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("SGTOOL_DATA") or REPO.parent / "shared" / "data")


def shared_data(name: str) -> Path:
    """Path of $SGTOOL_DATA/<name>, or skip the calling test with a reason."""
    path = SHARED_DATA / name
    if not path.exists():
        pytest.skip(
            f"real data {path} is absent: download it as docs/data.md says and set SGTOOL_DATA"
        )
    return path


@pytest.fixture
def tum_fr1_xyz() -> Path:
    return shared_data("tum_fr1_xyz")


@pytest.fixture
def replica_office0() -> Path:
    return shared_data("replica_office0")
