"""Shared test fixtures: the real data in ../shared/data, skipped cleanly when absent."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def shared_data(name: str) -> Path:
    """Path of ../shared/data/<name>, or skip the calling test with a reason."""
    path = SHARED_DATA / name
    if not path.exists():
        pytest.skip(f"real data {path} is absent (see ../shared/data/README.md)")
    return path


@pytest.fixture
def tum_fr1_xyz() -> Path:
    return shared_data("tum_fr1_xyz")


@pytest.fixture
def replica_office0() -> Path:
    return shared_data("replica_office0")
