"""Path-free lineage: a source is its bytes and its own name, never where it lay or how its path was spelt.

The same Udacity-shaped bag, copied into two folders and ingested by a relative and an absolute path from
two working directories, gives one version id; no file of the dataset holds a machine path; episode ids
come from the bag's own name; `dataset rebuild --check` finds the bags from any working directory, next
to the dataset or under `--sources DIR`, and names a file it cannot find.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import typer
from typer.testing import CliRunner

from karnet_cli.dataset import rebuild
from karnet_cli.ingest import udacity
from tests.karnet_data import bag_factory as bf

runner = CliRunner()
app = typer.Typer()
app.command("udacity")(udacity)
app.command("rebuild")(rebuild)

SPEC = bf.BagSpec(duration_s=2.5, extras=False)
FOLDER_ONE, FOLDER_TWO = "where_one_qx7", "where_two_qx7"  # names that no dataset byte may hold


def version_id(out: Path) -> str:
    return str(json.loads((out / "meta" / "manifest.json").read_text())["version_id"])


def ingest(bag: str, out: str) -> None:
    result = runner.invoke(app, ["udacity", bag, "--out", out])
    assert result.exit_code == 0, result.output


@pytest.fixture(scope="module")
def two_copies(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """One bag written once and copied into a second, deeper folder: the same bytes in two places."""
    root = tmp_path_factory.mktemp("lineage")
    (first,) = bf.write_drive(root / FOLDER_ONE / "sample", SPEC, stem="drive").paths
    second = root / FOLDER_TWO / "a" / "b" / first.name
    second.parent.mkdir(parents=True)
    shutil.copyfile(first, second)
    return first, second


@pytest.fixture(scope="module")
def built(two_copies: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Dataset A from a relative path (cwd: the bag's grandparent), B from an absolute path (cwd: out)."""
    first, second = two_copies
    outs = tmp_path_factory.mktemp("outs")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(first.parent.parent)
        ingest(f"sample/{first.name}", str(outs / "a"))
        mp.chdir(outs)
        ingest(str(second), "b")
    return outs / "a", outs / "b"


def test_the_same_bytes_give_the_same_version_id_wherever_they_lie(built: tuple[Path, Path]) -> None:
    a, b = built
    assert version_id(a) == version_id(b)
    recorded = json.loads((a / "meta" / "provenance.json").read_text())["source"]["files"]
    assert [f["name"] for f in recorded] == ["drive.bag"] and "inputs" not in recorded


def test_no_file_of_the_dataset_holds_a_machine_path(
    built: tuple[Path, Path], two_copies: tuple[Path, Path]
) -> None:
    needles = [str(p.parent).encode() for p in two_copies] + [FOLDER_ONE.encode(), FOLDER_TWO.encode()]
    needles.append(str(two_copies[0].parents[2]).encode())  # the pytest temporary root itself
    for root in built:
        files = [p for p in root.rglob("*") if p.is_file()]
        assert len(files) > 5
        for path in files:
            data = path.read_bytes()
            assert not [n for n in needles if n in data], path


def test_episode_ids_come_from_the_bag_name_not_its_folder(built: tuple[Path, Path]) -> None:
    for root in built:
        episodes = pq.read_table(root / "meta" / "episodes.parquet").to_pylist()
        assert [e["episode_id"] for e in episodes] == ["drive"]  # once "sample-drive" or "..-drive"
        assert episodes[0]["source_files"] == ["drive.bag"]


def test_rebuild_check_finds_the_sources_from_any_working_directory(
    two_copies: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    first, _ = two_copies
    beside = first.parents[1]  # FOLDER_ONE: the bag lies in sample/ below it
    dataset = beside / "ds"
    ingest(str(first), str(dataset))
    monkeypatch.chdir(tmp_path)  # nowhere near the bag or the dataset
    result = runner.invoke(app, ["rebuild", str(dataset), "--check"])  # found next to the dataset
    assert result.exit_code == 0 and "ok: the rebuild" in result.stdout, result.output
    moved = tmp_path / "elsewhere"
    shutil.copytree(dataset, moved)
    result = runner.invoke(app, ["rebuild", "elsewhere", "--check"])
    assert result.exit_code == 1
    assert "source file drive.bag (sha256 " in result.stderr and "--sources DIR" in result.stderr
    result = runner.invoke(app, ["rebuild", "elsewhere", "--check", "--sources", str(beside)])
    assert result.exit_code == 0 and "ok: the rebuild" in result.stdout, result.output
    shutil.rmtree(dataset)


def test_a_bag_dataset_card_says_how_to_rebuild_it(built: tuple[Path, Path]) -> None:
    card = (built[0] / "README.md").read_text()
    assert "karnet_recipe: 'karnet dataset rebuild DIR --out NEW --sources FOLDER'" in card
    assert f"karnet_version_id: {version_id(built[0])}" in card
