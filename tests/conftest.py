"""Shared test fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
# Real plant data lives beside the checkout (../shared/data), never copied into the repo.
SHARED_DATA = Path(os.environ.get("HRSG_SHARED_DATA", REPO.parent / "shared" / "data"))
XINAN_CSV = SHARED_DATA / "xinan-cfb-boiler" / "subset_C_30s.csv"
RECORDINGS = REPO / "recordings"


@pytest.fixture
def xinan_csv() -> Path:
    if not XINAN_CSV.exists():
        pytest.fail(f"real plant data missing: {XINAN_CSV} (expected ../shared/data)")
    return XINAN_CSV
