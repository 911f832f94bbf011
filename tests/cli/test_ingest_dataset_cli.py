"""CliRunner over `karnet ingest highway` and `karnet dataset info | verify`."""

from __future__ import annotations

import json
import shlex
import shutil
from pathlib import Path

from typer.testing import CliRunner

from karnet_cli.app import app

runner = CliRunner()


def test_help_lists_every_command_group() -> None:
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for word in ("ingest", "dataset", "train", "eval-classifier"):
        assert word in result.stdout


def test_ingest_highway_prints_the_version_id(tmp_path: Path) -> None:
    out = tmp_path / "hw"
    result = runner.invoke(
        app, ["ingest", "highway", "--out", str(out), "--episodes", "1", "--steps", "5", "--seed", "3"]
    )
    assert result.exit_code == 0, result.output
    version = json.loads((out / "meta" / "manifest.json").read_text())["version_id"]
    assert f"version id: {version}" in result.stdout


def test_a_pulsed_recipe_card_names_its_command_and_that_command_rebuilds_it(tmp_path: Path) -> None:
    args = ["ingest", "highway", "--episodes", "1", "--steps", "5", "--seed", "3"]
    first = runner.invoke(app, [*args, "--steering-impulse-rad", "0.25", "--out", str(tmp_path / "a")])
    assert first.exit_code == 0, first.output
    card = (tmp_path / "a" / "README.md").read_text()
    (recipe,) = [line for line in card.splitlines() if line.startswith("karnet_recipe: ")]
    assert recipe.endswith("--gnss-sigma-m 1.0 --steering-impulse-rad 0.25'")
    words = shlex.split(recipe.removeprefix("karnet_recipe: ").strip("'"))
    again = runner.invoke(app, [str(tmp_path / "b") if w == "DIR" else w for w in words[1:]])
    assert again.exit_code == 0, again.output
    version = json.loads((tmp_path / "a" / "meta" / "manifest.json").read_text())["version_id"]
    assert json.loads((tmp_path / "b" / "meta" / "manifest.json").read_text())["version_id"] == version


def test_ingest_refuses_an_existing_dataset(tiny_highway: Path) -> None:
    result = runner.invoke(
        app, ["ingest", "highway", "--out", str(tiny_highway), "--episodes", "1", "--steps", "2"]
    )
    assert result.exit_code == 1
    assert "already exists and is not empty; pass --overwrite" in result.stderr
    assert "Traceback" not in result.output


def test_info_json_has_the_documented_keys(tiny_highway: Path) -> None:
    result = runner.invoke(app, ["dataset", "info", str(tiny_highway), "--json"])
    assert result.exit_code == 0
    data = json.loads(result.stdout)
    assert {"version_id", "format_version", "episodes", "frames", "splits", "class_histogram"} <= set(data)
    assert data["episodes"] == 3 and sum(map(sum, data["class_histogram"].values())) == data["frames"]


def test_info_table_for_people(tiny_highway: Path) -> None:
    result = runner.invoke(app, ["dataset", "info", str(tiny_highway)])
    assert result.exit_code == 0 and "class histogram" in result.stdout


def test_verify_passes_then_names_a_damaged_shard(tmp_path: Path, tiny_highway: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(tiny_highway, copy)
    assert runner.invoke(app, ["dataset", "verify", str(copy)]).exit_code == 0
    (copy / "data" / "train" / "shard-00002.parquet").unlink()
    result = runner.invoke(app, ["dataset", "verify", str(copy)])
    assert result.exit_code == 1
    assert "data/train/shard-00002.parquet: missing" in result.stderr


def test_a_folder_that_is_not_a_dataset_gets_one_line(tmp_path: Path) -> None:
    result = runner.invoke(app, ["dataset", "info", str(tmp_path)])
    assert result.exit_code == 1
    assert result.stderr.strip().count("\n") == 0
    assert "not a karnet dataset" in result.stderr and "karnet ingest highway" in result.stderr
