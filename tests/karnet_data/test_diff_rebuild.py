"""Dataset diff and rebuild: two seeds are told apart by name, a recorded recipe rebuilds to its version id."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from karnet_data.build.pipeline import build_dataset
from karnet_data.build.rebuild import check_source_files, rebuild, version_drift
from karnet_data.errors import DatasetError, SourceError
from karnet_data.format.dataset import open_dataset
from karnet_data.format.integrity import IntegrityError
from karnet_data.format.schema import PROVENANCE_PATH
from karnet_data.lineage.commit import refresh_derived
from karnet_data.lineage.diff import Change, StatChange, describe, diff_datasets, flatten
from karnet_data.lineage.manifest import library_versions
from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource
from karnet_data.stages.recipe import IngestConfig

SMALL = {"episodes": 2, "steps": 8}


def build(root: Path, seed: int) -> Path:
    build_dataset(HighwaySource(HighwayConfig(**SMALL, seed=seed)), IngestConfig(), root)
    return root


@pytest.fixture(scope="module")
def seeds(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("seeds")
    return build(base / "s4", 4), build(base / "s5", 5)


def edit_provenance(root: Path, **source: object) -> None:
    path = root / PROVENANCE_PATH
    provenance = json.loads(path.read_text())
    provenance["source"].update(source)
    path.write_text(json.dumps(provenance, indent=2, sort_keys=True) + "\n")


def copy_of(root: Path, tmp_path: Path) -> Path:
    copy = tmp_path / root.name
    shutil.copytree(root, copy)
    return copy


# --- diff -----------------------------------------------------------------------------------------


def test_diff_of_two_seeds_names_the_seed_and_the_changed_shards(seeds: tuple[Path, Path]) -> None:
    d = diff_datasets(*seeds)
    assert not d.identical
    assert d.recipe == [Change("source.seed", "changed", 4, 5)]
    assert d.episodes.added == ["racetrack-s5-e0000", "racetrack-s5-e0001"]
    assert d.episodes.removed == ["racetrack-s4-e0000", "racetrack-s4-e0001"]
    assert {"data/train/shard-00000.parquet", "data/train/shard-00001.parquet"} <= {c.key for c in d.files}
    words = "\n".join(describe(d))
    assert "source.seed: 4 -> 5" in words and "data/train/shard-00000.parquet" in words
    assert json.loads(json.dumps(d.to_dict()))["recipe"][0]["key"] == "source.seed"


def test_a_dataset_diffed_with_itself_is_identical(seeds: tuple[Path, Path]) -> None:
    d = diff_datasets(seeds[0], seeds[0])
    assert d.identical and not (d.recipe or d.episodes or d.files or d.stats or d.info)
    assert "identical: same version id" in describe(d)


def test_flatten_keys_nested_settings_and_files_by_path() -> None:
    flat = flatten({"source": {"seed": 4, "files": [{"path": "a.bag", "sha256": "x"}], "range": [1, 2]}})
    assert flat == {"source.seed": 4, "source.files[a.bag].sha256": "x", "source.range": [1, 2]}


def test_statistics_change_is_relative_to_the_first_dataset() -> None:
    assert StatChange("speed_mps", "mean", 10.0, 12.0).relative == pytest.approx(0.2)
    assert StatChange("speed_mps", "mean", 0.0, 1.0).relative is None


def test_diff_of_a_folder_that_is_not_a_dataset_names_it(tmp_path: Path, seeds: tuple[Path, Path]) -> None:
    with pytest.raises(DatasetError, match="not a karnet dataset"):
        diff_datasets(seeds[0], tmp_path)


# --- rebuild --------------------------------------------------------------------------------------


def test_rebuild_of_a_fresh_dataset_gives_its_version_id_and_leaves_nothing(seeds: tuple[Path, Path]) -> None:
    result = rebuild(seeds[0])
    assert result.matches and result.differing_files == [] and result.path is None
    assert result.reason() == ""
    assert not list(seeds[0].parent.glob(".*rebuild*"))


def test_rebuild_check_refuses_a_dataset_whose_recipe_was_edited(
    seeds: tuple[Path, Path], tmp_path: Path
) -> None:
    copy = copy_of(seeds[0], tmp_path)
    edit_provenance(copy, steps=6)
    with pytest.raises(
        IntegrityError,
        match=rf"cannot compare: {copy} fails verification: .*meta/provenance.json: .*modified",
    ):
        rebuild(copy)


def test_a_rebuild_into_a_new_folder_after_an_edit_says_why(seeds: tuple[Path, Path], tmp_path: Path) -> None:
    copy = copy_of(seeds[0], tmp_path)
    edit_provenance(copy, steps=6)
    result = rebuild(copy, tmp_path / "edited")
    assert not result.matches
    assert "meta/provenance.json was changed after the build" in result.reason()
    assert {"data/train/shard-00000.parquet", "meta/provenance.json"} <= {
        c.key for c in result.differing_files
    }
    assert any("no longer matches its manifest (meta/provenance.json)" in w for w in result.warnings)


def test_rebuild_into_a_new_folder_keeps_it(seeds: tuple[Path, Path], tmp_path: Path) -> None:
    result = rebuild(seeds[1], tmp_path / "again")
    assert result.matches and result.path == tmp_path / "again"
    assert open_dataset(tmp_path / "again").version_id == open_dataset(seeds[1]).version_id


def test_rebuild_refuses_to_write_over_its_own_dataset(seeds: tuple[Path, Path]) -> None:
    with pytest.raises(DatasetError, match="is the dataset being rebuilt"):
        rebuild(seeds[0], seeds[0])


def test_a_missing_source_file_is_named_before_building(seeds: tuple[Path, Path], tmp_path: Path) -> None:
    copy = copy_of(seeds[0], tmp_path)
    gone = tmp_path / "drive.bag"
    edit_provenance(copy, files=[{"name": gone.name, "sha256": "ab" * 32, "size": 3}])
    with pytest.raises(SourceError, match=r"drive\.bag \(sha256 abababababab\) is missing.*--sources"):
        check_source_files(open_dataset(copy, check=False))


def test_a_changed_source_file_is_named_before_building(seeds: tuple[Path, Path], tmp_path: Path) -> None:
    copy = copy_of(seeds[0], tmp_path)
    bag = tmp_path / "drive.bag"
    bag.write_bytes(b"new")
    edit_provenance(copy, files=[{"name": bag.name, "sha256": "ab" * 32, "size": 3}])  # found next to it
    with pytest.raises(SourceError, match=rf"source file {bag} changed since .* restore the original"):
        rebuild(copy, tmp_path / "out")


def test_version_drift_names_each_library_that_differs() -> None:
    recorded = {**library_versions(), "numpy": "0.0"}
    assert version_drift(recorded) == [f"numpy 0.0 recorded, {library_versions()['numpy']} installed"]
    assert version_drift(library_versions()) == []


def test_card_refresh_refuses_a_dataset_whose_content_changed(
    seeds: tuple[Path, Path], tmp_path: Path
) -> None:
    copy = copy_of(seeds[0], tmp_path)
    (copy / "meta" / "stats.json").write_text("{}\n")
    with pytest.raises(DatasetError, match=r"meta/stats.json: 3 bytes, .*karnet dataset verify"):
        refresh_derived(copy)
