"""Integrity on every read: a damaged dataset is named at open or at the first read of the damaged shard."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_data.build.rebuild import rebuild
from karnet_data.export.mcap import episode_ids, write_episode_mcap
from karnet_data.format.dataset import open_dataset
from karnet_data.format.integrity import IntegrityError, outside_lines, read_shard
from karnet_data.format.metadata import FileEntry, Manifest
from karnet_data.format.schema import EPISODES_PATH
from karnet_data.lineage.diff import diff_datasets
from karnet_models.windows import FrameIndex

SHARD = "data/train/shard-00001.parquet"


@pytest.fixture
def copy(tiny_highway: Path, tmp_path: Path) -> Path:
    """A private copy of the session's highway dataset, free to damage."""
    return Path(shutil.copytree(tiny_highway, tmp_path / "copy"))


def flip_byte(path: Path) -> None:
    """Invert the middle byte: same size, so only a hash can tell."""
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def test_diff_refuses_a_dataset_with_a_deleted_shard(copy: Path, tiny_highway: Path) -> None:
    (copy / SHARD).unlink()
    with pytest.raises(
        IntegrityError,
        match=rf"cannot compare: {copy} fails verification: {copy / SHARD}: listed in meta/manifest.json "
        rf"but missing; run `karnet dataset verify {copy}`",
    ):
        diff_datasets(copy, tiny_highway)


def test_diff_refuses_a_dataset_with_a_flipped_byte_in_a_shard(copy: Path, tiny_highway: Path) -> None:
    flip_byte(copy / SHARD)
    with pytest.raises(
        IntegrityError, match=rf"cannot compare: {copy} fails verification: {copy / SHARD}: sha256"
    ):
        diff_datasets(tiny_highway, copy)


def test_training_data_reading_names_a_shard_with_a_flipped_byte(copy: Path) -> None:
    flip_byte(copy / SHARD)
    dataset = open_dataset(copy)  # sizes are right: the cheap check at open passes
    with pytest.raises(
        IntegrityError, match=rf"{copy / SHARD}: sha256 .* modified; run `karnet dataset verify"
    ):
        FrameIndex(dataset)


def test_frame_index_verifies_every_shard_once(tiny_highway: Path) -> None:
    dataset = open_dataset(tiny_highway)
    FrameIndex(dataset)
    assert dataset.verified == set(dataset.info.shards)


def test_a_truncated_episodes_parquet_is_refused_at_open(copy: Path) -> None:
    path = copy / EPISODES_PATH
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(IntegrityError, match=rf"{path}: 100 bytes, meta/manifest.json records \d+"):
        open_dataset(copy)


def test_an_edited_meta_file_of_the_same_size_is_refused_at_open(copy: Path) -> None:
    flip_byte(copy / EPISODES_PATH)
    with pytest.raises(IntegrityError, match=rf"{copy / EPISODES_PATH}: sha256 .* modified"):
        open_dataset(copy)


def test_export_of_a_corrupted_dataset_fails_and_writes_nothing(copy: Path, tmp_path: Path) -> None:
    flip_byte(copy / SHARD)
    ds = open_dataset(copy)
    out = tmp_path / "episode.mcap"
    with pytest.raises(IntegrityError, match=rf"{copy / SHARD}: sha256"):
        write_episode_mcap(ds, episode_ids(ds)[1], out)
    assert not out.exists() and list(tmp_path.glob(".episode.mcap.tmp-*")) == []


def test_rebuild_check_refuses_a_corrupted_dataset(copy: Path) -> None:
    flip_byte(copy / SHARD)
    with pytest.raises(
        IntegrityError, match=rf"cannot compare: {copy} fails verification: {copy / SHARD}: sha256"
    ):
        rebuild(copy)


def test_a_symlink_leaving_the_dataset_is_refused(copy: Path, tmp_path: Path) -> None:
    outside = tmp_path / "elsewhere.parquet"
    shutil.move(copy / SHARD, outside)
    (copy / SHARD).symlink_to(outside)  # the same bytes, so only where it points is wrong
    with pytest.raises(IntegrityError, match=rf"{copy / SHARD}: leads outside the dataset \(to {outside}\)"):
        open_dataset(copy)
    assert outside_lines(copy, open_dataset(copy, check=False).manifest) == [
        f"{SHARD}: leads outside the dataset (to {outside})"
    ]


def test_a_symlink_inside_the_dataset_is_accepted(copy: Path) -> None:
    moved = copy / "data" / "moved.parquet"
    shutil.move(copy / SHARD, moved)
    (copy / SHARD).symlink_to(moved)
    open_dataset(copy, check=True)  # `moved.parquet` is unlisted: only `verify` reports it


def test_an_unparsable_shard_is_one_error_naming_it(tmp_path: Path) -> None:
    junk = b"PAR1 not a parquet file PAR1"
    (tmp_path / "data").mkdir()
    (tmp_path / SHARD).parent.mkdir(parents=True)
    (tmp_path / SHARD).write_bytes(junk)
    entry = FileEntry(path=SHARD, size=len(junk), sha256=hashlib.sha256(junk).hexdigest())
    manifest = Manifest(version_id="v", files=(entry,))
    with pytest.raises(
        IntegrityError, match=rf"{tmp_path / SHARD}: not a readable shard \(.*\); run `karnet"
    ):
        read_shard(tmp_path, manifest, SHARD, set())


def test_read_shard_parses_from_the_bytes_it_hashed(tmp_path: Path) -> None:
    (tmp_path / "data").mkdir()
    (tmp_path / SHARD).parent.mkdir(parents=True)
    pq.write_table(pa.table({"a": [1, 2, 3], "b": ["x", "y", "z"]}), tmp_path / SHARD, row_group_size=2)
    data = (tmp_path / SHARD).read_bytes()
    entry = FileEntry(path=SHARD, size=len(data), sha256=hashlib.sha256(data).hexdigest())
    verified: set[str] = set()
    shard = read_shard(tmp_path, Manifest(version_id="v", files=(entry,)), SHARD, verified, ["b", "c"])
    assert shard.table.to_pydict() == {"b": ["x", "y", "z"]}  # "c" is absent: the caller names it
    assert shard.names == ("a", "b") and shard.group_rows == (2, 1) and verified == {SHARD}


def test_verify_still_lists_a_missing_shard(copy: Path) -> None:
    (copy / SHARD).unlink()
    result = CliRunner().invoke(app, ["dataset", "verify", str(copy)])
    assert result.exit_code == 1
    assert f"{copy / SHARD}: missing" in result.stderr
