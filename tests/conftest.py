"""Shared fixtures. Tests that need ../shared/data skip when it is absent, unless
TPP_REQUIRE_DATA=1 (set by CI), which turns the skip into a failure."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

DATA_DIR = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if DATA_DIR.is_dir():
        return DATA_DIR
    message = f"real data not found at {DATA_DIR}"
    if os.environ.get("TPP_REQUIRE_DATA") == "1":
        pytest.fail(message + " (TPP_REQUIRE_DATA=1)")
    pytest.skip(message)
