"""Ids and contents bound together (format/integrity.agreement_lines): every reader refuses, in one line
naming the file and `karnet dataset verify`, a manifest whose version id is not the hash of what it
lists and shards that disagree with the episode table; `verify` reports at least the same. The
tampering here recomputes every hash, as someone covering their tracks would."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_data.build.pipeline import build_dataset
from karnet_data.format.dataset import open_dataset
from karnet_data.format.integrity import IntegrityError
from karnet_data.format.metadata import write_meta
from karnet_data.format.schema import INFO_PATH, MANIFEST_PATH
from karnet_data.lineage.manifest import build_manifest, with_derived
from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource
from karnet_data.stages.recipe import IngestConfig
from tests.conftest import TINY_HIGHWAY

runner = CliRunner()
SHARD = "data/test/shard-00000.parquet"  # episode racetrack-s0-e0000's test frames


@pytest.fixture(scope="module")
def other_highway(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Another valid dataset (another seed): its shards have the same names and other episodes."""
    out = tmp_path_factory.mktemp("other") / "hw"
    build_dataset(HighwaySource(HighwayConfig(**TINY_HIGHWAY, seed=1)), IngestConfig(), out)
    return out


def copied(tiny: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(tiny, tmp_path / "hw"))


def recommit(root: Path) -> None:
    """Every file hashed again and the version id recomputed: the manifest agrees with the files."""
    write_meta(root, with_derived(root, build_manifest(root, exclude_derived=True)))


def cli(*args: object) -> tuple[int, list[str]]:
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return result.exit_code, result.stderr.strip().splitlines()


def refused_by_every_reader(root: Path, message: str) -> None:
    """open_dataset, info, export mcap and train refuse in one line; verify names it too."""
    with pytest.raises(IntegrityError, match=message) as raised:
        open_dataset(root)
    assert "\n" not in str(raised.value) and str(raised.value).endswith(f"run `karnet dataset verify {root}`")
    for args in (
        ["dataset", "info", root],
        ["export", "mcap", root, "--all", "--out", root.parent / "views"],
        [
            "train",
            "classifier",
            "--input",
            "ekf",
            "--data",
            root,
            "--out",
            root.parent / "run",
            "--max-steps",
            "1",
        ],
    ):
        code, err = cli(*args)
        assert code == 1 and err == [f"error: {raised.value}"], (args, err)
    assert not (root.parent / "views").exists() and not (root.parent / "run").exists()
    code, err = cli("dataset", "verify", root)
    assert code == 1 and any(re.search(message, line) for line in err), err  # verify checks as much


@pytest.mark.parametrize("edited", ["0" * 64, "another dataset's"])
def test_a_hand_edited_version_id_is_refused_by_every_reader(
    tiny_highway: Path, other_highway: Path, tmp_path: Path, edited: str
) -> None:
    root = copied(tiny_highway, tmp_path)
    manifest = json.loads((root / MANIFEST_PATH).read_text())
    manifest["version_id"] = open_dataset(other_highway).version_id if edited != "0" * 64 else edited
    (root / MANIFEST_PATH).write_text(json.dumps(manifest))
    refused_by_every_reader(
        root, r"meta/manifest\.json: version_id \w{12} is not the hash of the files it lists"
    )


def test_a_valid_shard_of_another_dataset_swapped_in_is_refused(
    tiny_highway: Path, other_highway: Path, tmp_path: Path
) -> None:
    root = copied(tiny_highway, tmp_path)
    shutil.copyfile(other_highway / SHARD, root / SHARD)
    recommit(root)
    refused_by_every_reader(
        root,
        rf"{SHARD}: holds episode racetrack-s1-e0000, meta/episodes\.parquet lists it for episode "
        r"racetrack-s0-e0000: a shard of another dataset or episode",
    )


def test_a_shard_of_another_episode_or_of_fewer_frames_is_refused(tiny_highway: Path, tmp_path: Path) -> None:
    root = copied(tiny_highway, tmp_path)
    shutil.copyfile(root / "data/test/shard-00001.parquet", root / SHARD)  # this dataset's, other episode
    recommit(root)
    with pytest.raises(IntegrityError, match=rf"{SHARD}: holds episode racetrack-s0-e0001"):
        open_dataset(root)
    shutil.copyfile(tiny_highway / SHARD, root / SHARD)
    table = pq.read_table(root / SHARD)
    pq.write_table(table.slice(0, table.num_rows - 1), root / SHARD)  # the right episode, a frame short
    recommit(root)
    with pytest.raises(IntegrityError, match=rf"{SHARD}: 3 frames of split test, .* records 4 there"):
        open_dataset(root)


def test_a_shard_removed_with_its_manifest_entry_fails_verify_as_it_fails_the_readers(
    tiny_highway: Path, tmp_path: Path
) -> None:
    root = copied(tiny_highway, tmp_path)
    (root / SHARD).unlink()
    recommit(root)  # the manifest no longer lists it, and its id is the hash of what it lists
    refused_by_every_reader(root, rf"{SHARD}: a shard not listed in meta/manifest\.json")


def test_counts_of_info_json_that_the_episode_table_does_not_hold_are_refused(
    tiny_highway: Path, tmp_path: Path
) -> None:
    root = copied(tiny_highway, tmp_path)
    info = json.loads((root / INFO_PATH).read_text())
    frames = info["frames"]
    info["frames"] += 10
    (root / INFO_PATH).write_text(json.dumps(info))
    recommit(root)
    shown = rf"info\.json: 3 episodes of {frames + 10} frames, meta/episodes\.parquet holds 3 of {frames}"
    with pytest.raises(IntegrityError, match=shown):
        open_dataset(root)


def test_a_symlinked_data_folder_is_named_once_per_shard(tiny_highway: Path, tmp_path: Path) -> None:
    root = copied(tiny_highway, tmp_path)
    (root / "data").rename(tmp_path / "elsewhere")
    (root / "data").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(IntegrityError, match="leads outside the dataset"):
        open_dataset(root)
    code, err = cli("dataset", "verify", root)
    shards = open_dataset(tiny_highway).info.shards
    assert code == 1 and err[-1].startswith(f"error: {root}: {len(shards)} problem(s)")
    for shard in shards:
        assert sum(1 for line in err if line.startswith(f"{root / shard}:")) == 1, shard


def test_an_untouched_dataset_agrees_and_verifies(tiny_highway: Path) -> None:
    assert open_dataset(tiny_highway).version_id
    code, err = cli("dataset", "verify", tiny_highway)
    assert code == 0 and err == []


def test_a_shard_without_footer_statistics_is_checked_from_its_columns(
    tiny_highway: Path, other_highway: Path, tmp_path: Path
) -> None:
    root = copied(tiny_highway, tmp_path)
    pq.write_table(pq.read_table(root / SHARD), root / SHARD, write_statistics=False)
    recommit(root)
    assert open_dataset(root).version_id  # the same frames, told from the columns themselves
    pq.write_table(pq.read_table(other_highway / SHARD), root / SHARD, write_statistics=False)
    recommit(root)
    with pytest.raises(IntegrityError, match=rf"{SHARD}: holds episode racetrack-s1-e0000"):
        open_dataset(root)
