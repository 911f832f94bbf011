"""The data card's licence reaches Hugging Face `datasets`, not only the Hub's page."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.data_cards.cards import header


def test_load_dataset_fills_info_license_from_the_card(
    tiny_highway: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    datasets = pytest.importorskip("datasets")
    assert header(tiny_highway / "README.md")["license"] == "mit"
    builder = datasets.load_dataset_builder(str(tiny_highway), cache_dir=str(tmp_path / "cache"))
    assert builder.info.license == "mit"
