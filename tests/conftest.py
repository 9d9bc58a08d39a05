"""Shared test fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PLUS_DIR = (REPO / ".." / "shared" / "data" / "plus").resolve()


@pytest.fixture(scope="session")
def plus_dir() -> Path:
    """The PLUS toolkit reference data, read in place; tests that need it skip where it is absent."""
    if not PLUS_DIR.is_dir():
        pytest.skip(f"PLUS reference data not found at {PLUS_DIR} (it lives in ../shared/data/plus)")
    return PLUS_DIR


def plus_file(name: str) -> Path:
    p = PLUS_DIR / name
    if not p.is_file():
        pytest.skip(f"PLUS reference file {p} is absent")
    return p
