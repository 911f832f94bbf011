"""The committed data cards cannot go stale silently.

- every generated card records how to build it (`karnet_recipe`) and what that build gives
  (`karnet_version_id`, `karnet_recipe_id`);
- the tiny card is rebuilt from its recorded command and must equal the new README.md byte for byte,
  so any change of code, config or libraries that moves a version id (or a number of the card) fails here;
- every generated card's recorded command must plan today the recipe id the card records (cheap: no build),
  which catches a change of the recipe's settings, defaults or library versions for the default card too.

Fix a failure with `python -m tests.data_cards.regenerate`. With other library versions installed than
a card records, the version and recipe ids differ by design: those checks are skipped, naming the library.
So is the rebuild on a machine whose float kernels (numpy's SIMD targets, OpenBLAS's core) are not the
ones the card was built with (data_cards/kernels.json): the same code and libraries give other last bits
there, so another version id (same-machine determinism is what a version id promises).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

import karnet_data.build.pipeline as pipeline
from karnet_cli.app import app
from karnet_data.lineage.manifest import library_versions
from tests.data_cards.cards import (
    CARDS_DIR,
    GENERATED,
    HAND_WRITTEN,
    float_kernels,
    header,
    library_line,
    recipe_args,
    recorded_kernels,
)

runner = CliRunner()
FIX = "regenerate the cards with `python -m tests.data_cards.regenerate`"


def skip_on_other_libraries(card: Path) -> None:
    recorded, installed = library_line(card), library_versions()
    names = sorted(set(recorded) | set(installed))
    differ = [
        f"{k} {recorded.get(k)} != {installed.get(k)}" for k in names if recorded.get(k) != installed.get(k)
    ]
    if differ:
        pytest.skip(f"{card.name} was built with other library versions ({'; '.join(differ)})")


def test_every_committed_card_is_generated_or_written_by_hand() -> None:
    assert sorted(p.name for p in CARDS_DIR.glob("*.md")) == sorted([*GENERATED, *HAND_WRITTEN])


@pytest.mark.parametrize("name", sorted(GENERATED))
def test_a_generated_card_records_how_to_build_it(name: str) -> None:
    card = CARDS_DIR / name
    fields = header(card)
    assert re.fullmatch(r"[0-9a-f]{64}", fields["karnet_version_id"]), name
    assert f"- version id: `{fields['karnet_version_id']}`" in card.read_text()
    assert fields["karnet_recipe"].startswith("karnet ingest ") and " --out DIR" in fields["karnet_recipe"]


@pytest.mark.parametrize("name", sorted(GENERATED))
def test_a_card_command_plans_the_recipe_id_the_card_records(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    card = CARDS_DIR / name
    skip_on_other_libraries(card)
    planned: list[str] = []

    class Planned(Exception):
        pass

    def plan_only(source: Any, config: Any, out: Path, **_: Any) -> None:
        planned.append(pipeline.planned_recipe_id(source, config))
        raise Planned  # stop before any simulation: the plan is all this test needs

    monkeypatch.setattr(pipeline, "build_dataset", plan_only)
    result = runner.invoke(app, recipe_args(card, tmp_path / "ds"))
    assert isinstance(result.exception, Planned), result.output
    assert planned == [header(card)["karnet_recipe_id"]], f"{name} is stale: {FIX}"


def test_the_tiny_card_is_what_its_recorded_command_builds_today(tmp_path: Path) -> None:
    card = CARDS_DIR / "highway-tiny.md"
    skip_on_other_libraries(card)
    if recorded_kernels(card.name) != float_kernels():
        pytest.skip(f"{card.name} was built where other float kernels ran ({recorded_kernels(card.name)})")
    result = runner.invoke(app, recipe_args(card, tmp_path / "ds"))
    assert result.exit_code == 0, result.output
    built = (tmp_path / "ds" / "README.md").read_text()
    assert header(card)["karnet_version_id"] in result.stdout, f"{card.name}: the version id moved; {FIX}"
    assert built == card.read_text(), f"{card.name} differs from a fresh build's README.md; {FIX}"
