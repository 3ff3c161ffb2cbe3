"""Shared fixtures. External data lives in ../shared/data (absent in a user's fresh clone)."""
from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The external test material folder; skips the test when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"external test data not found at {SHARED_DATA} (only present beside the CI checkout)")
    return SHARED_DATA
