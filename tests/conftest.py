"""Shared fixtures: the real recordings beside the checkout, skipped cleanly when absent."""

from __future__ import annotations

from pathlib import Path

import pytest

REAL_FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "real"


@pytest.fixture
def real_fixtures() -> Path:
    """`../shared/fixtures/real/` (see its MANIFEST.md); the test is skipped when it is absent."""
    if not REAL_FIXTURES.is_dir():
        pytest.skip(f"real recordings not found at {REAL_FIXTURES}")
    return REAL_FIXTURES


TINY_HIGHWAY = {"episodes": 3, "steps": 24}


@pytest.fixture(scope="session")
def tiny_highway(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real highway-env dataset of 3 short episodes, built once per test session (read-only)."""
    from karnet_data.build.pipeline import build_dataset
    from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource
    from karnet_data.stages.recipe import IngestConfig

    out = tmp_path_factory.mktemp("tiny") / "hw"
    build_dataset(HighwaySource(HighwayConfig(**TINY_HIGHWAY)), IngestConfig(), out)
    return out


@pytest.fixture(autouse=True)
def _no_timed_status_lines(monkeypatch: pytest.MonkeyPatch) -> None:
    """Off a terminal a CLI phase's status line appears once the phase has lasted 2 s (karnet_cli.common);
    tests hold it back, so what they read never depends on the machine's speed (test_progress_cli.py sets
    it to print at once)."""
    monkeypatch.setattr("karnet_cli.common.STATUS_AFTER_S", float("inf"))
