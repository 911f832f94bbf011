"""CliRunner over `karnet export mcap` and `karnet dataset diff | rebuild | card`.

The commands are composed here as `karnet_cli.app` composes them (`export.app` under `export`, the
command functions of `dataset` under `dataset`), so these tests do not depend on that wiring.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner, Result

from karnet_cli import dataset as dataset_cli
from karnet_cli import export
from karnet_data.format.dataset import open_dataset
from karnet_data.format.schema import CARD_PATH, PROVENANCE_PATH

runner = CliRunner()


def make_app() -> typer.Typer:
    app = typer.Typer()
    dataset = typer.Typer()
    for name in ("diff", "rebuild", "card"):
        dataset.command(name)(getattr(dataset_cli, name))
    app.add_typer(dataset, name="dataset")
    app.add_typer(export.app, name="export")
    return app


APP = make_app()


def invoke(*args: str | Path) -> Result:
    return runner.invoke(APP, [str(a) for a in args])


@pytest.fixture(scope="module")
def seeds(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from karnet_cli.app import app

    base = tmp_path_factory.mktemp("cli-seeds")
    for seed in (4, 5):
        args = ["ingest", "highway", "--out", str(base / f"s{seed}"), "--episodes", "1", "--steps", "6"]
        assert runner.invoke(app, [*args, "--seed", str(seed)]).exit_code == 0
    return base / "s4", base / "s5"


def copy_of(root: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    return copy


def episode_ids(root: Path) -> list[str]:
    return [str(e) for e in open_dataset(root).episodes().column("episode_id").to_pylist()]


# --- export mcap ----------------------------------------------------------------------------------


def test_export_mcap_writes_one_episode_where_asked(tiny_highway: Path, tmp_path: Path) -> None:
    out = tmp_path / "drive.mcap"
    result = invoke("export", "mcap", tiny_highway, "--episode", episode_ids(tiny_highway)[0], "--out", out)
    assert result.exit_code == 0, result.output
    assert out.read_bytes()[:8] == b"\x89MCAP0\r\n" and f"wrote {out}" in result.stdout


def test_export_mcap_all_into_the_dataset_keeps_it_verified(tiny_highway: Path, tmp_path: Path) -> None:
    from karnet_cli.app import app

    copy = copy_of(tiny_highway, tmp_path)
    result = invoke("export", "mcap", copy, "--all")
    assert result.exit_code == 0, result.output
    assert sorted(p.stem for p in (copy / "mcap").iterdir()) == episode_ids(copy)
    assert runner.invoke(app, ["dataset", "verify", str(copy)]).exit_code == 0


def test_export_mcap_all_into_another_folder(tiny_highway: Path, tmp_path: Path) -> None:
    result = invoke("export", "mcap", tiny_highway, "--all", "--out", tmp_path / "views")
    assert result.exit_code == 0, result.output
    assert len(list((tmp_path / "views").glob("*.mcap"))) == len(episode_ids(tiny_highway))


def test_export_mcap_an_unknown_episode_is_one_line(tiny_highway: Path, tmp_path: Path) -> None:
    result = invoke("export", "mcap", tiny_highway, "--episode", "nope", "--out", tmp_path / "x.mcap")
    assert result.exit_code == 1
    assert result.stderr.strip().count("\n") == 0
    assert "no episode 'nope'" in result.stderr and "karnet dataset info" in result.stderr


def test_export_mcap_needs_an_episode_or_all(tiny_highway: Path) -> None:
    result = invoke("export", "mcap", tiny_highway)
    assert result.exit_code == 2 and "--episode ID and --all" in result.output


@pytest.mark.parametrize(
    "command",
    [
        ["export", "mcap", "{dir}", "--all"],
        ["dataset", "diff", "{dir}", "{dir}"],
        ["dataset", "rebuild", "{dir}", "--check"],
        ["dataset", "card", "{dir}"],
    ],
)
def test_a_folder_that_is_not_a_dataset_gets_one_line(command: list[str], tmp_path: Path) -> None:
    result = invoke(*(part.format(dir=tmp_path) for part in command))
    assert result.exit_code == 1
    assert result.stderr.strip().count("\n") == 0
    assert "not a karnet dataset" in result.stderr and "Traceback" not in result.output


# --- dataset diff ---------------------------------------------------------------------------------


def test_diff_names_the_seed_and_exits_1(seeds: tuple[Path, Path]) -> None:
    result = invoke("dataset", "diff", *seeds)
    assert result.exit_code == 1
    assert "source.seed: 4 -> 5" in result.stdout and "data/train/shard-00000.parquet" in result.stdout


def test_diff_json_for_machines(seeds: tuple[Path, Path]) -> None:
    result = invoke("dataset", "diff", *seeds, "--json")
    data = json.loads(result.stdout)
    assert result.exit_code == 1 and data["identical"] is False
    assert data["recipe"] == [{"key": "source.seed", "kind": "changed", "before": 4, "after": 5}]


def test_diff_of_identical_datasets_exits_0(seeds: tuple[Path, Path], tmp_path: Path) -> None:
    result = invoke("dataset", "diff", seeds[0], copy_of(seeds[0], tmp_path))
    assert result.exit_code == 0 and "identical: same version id" in result.stdout


# --- dataset rebuild ------------------------------------------------------------------------------


def test_rebuild_check_passes_on_a_fresh_dataset(seeds: tuple[Path, Path]) -> None:
    result = invoke("dataset", "rebuild", seeds[0], "--check")
    assert result.exit_code == 0, result.output
    assert "gives the recorded version id" in result.stdout


def test_rebuild_check_fails_after_the_recipe_was_edited(seeds: tuple[Path, Path], tmp_path: Path) -> None:
    copy = copy_of(seeds[0], tmp_path)
    provenance = json.loads((copy / PROVENANCE_PATH).read_text())
    provenance["source"]["seed"] = 7
    (copy / PROVENANCE_PATH).write_text(json.dumps(provenance, indent=2, sort_keys=True) + "\n")
    result = invoke("dataset", "rebuild", copy, "--check")
    assert result.exit_code == 1
    assert f"cannot compare: {copy} fails verification" in result.stderr
    assert "meta/provenance.json: sha256" in result.stderr and "karnet dataset verify" in result.stderr


def test_rebuild_needs_check_or_out(seeds: tuple[Path, Path]) -> None:
    result = invoke("dataset", "rebuild", seeds[0])
    assert result.exit_code == 2 and "--check and --out NEW" in result.output


# --- dataset card ---------------------------------------------------------------------------------


def test_card_regenerates_the_readme_and_prints_its_path(seeds: tuple[Path, Path], tmp_path: Path) -> None:
    copy = copy_of(seeds[0], tmp_path)
    (copy / CARD_PATH).unlink()
    result = invoke("dataset", "card", copy)
    assert result.exit_code == 0, result.output
    assert f"wrote {copy / CARD_PATH}" in result.stdout
    assert (copy / CARD_PATH).read_text() == (seeds[0] / CARD_PATH).read_text()
