"""Shared fixtures: the real recordings beside the checkout, skipped cleanly when absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# The project sets this itself in karnet_data.sources.highway; tests that import pygame first need it too.
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

REAL_FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "real"


@pytest.fixture
def real_fixtures() -> Path:
    """`../shared/fixtures/real/` (see its MANIFEST.md); the test is skipped when it is absent."""
    if not REAL_FIXTURES.is_dir():
        pytest.skip(f"real recordings not found at {REAL_FIXTURES}")
    return REAL_FIXTURES
