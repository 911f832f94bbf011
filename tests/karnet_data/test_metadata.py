"""Typed meta files and the one image decoder: a damaged file is an error naming the file and the key."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from karnet_data.errors import DatasetError
from karnet_data.format.dataset import open_dataset
from karnet_data.format.images import decode_image
from karnet_data.format.metadata import (
    DatasetInfo,
    Episodes,
    Manifest,
    MetaRecord,
    Provenance,
    Stats,
    write_meta,
)
from karnet_data.format.schema import EPISODES_PATH, INFO_PATH, MANIFEST_PATH, PROVENANCE_PATH


def _edited(tiny_highway: Path, tmp_path: Path, relpath: str, edit: Callable[[Any], object]) -> Path:
    copy = tmp_path / "copy"
    shutil.copytree(tiny_highway, copy)
    data = json.loads((copy / relpath).read_text())
    edit(data)
    (copy / relpath).write_text(json.dumps(data))
    return copy


def test_info_reads_as_attributes(tiny_highway: Path) -> None:
    ds = open_dataset(tiny_highway)
    assert (ds.info.image.height, ds.info.image.width, ds.info.image.channels) == (256, 256, 1)
    assert ds.info.image.codec == "png" and ds.info.source == "highway"
    assert ds.info.recipe_id == ds.recipe_id and len(ds.info.shards) == 3 * ds.info.episodes == 9
    assert [f.path for f in ds.manifest.files] == sorted(f.path for f in ds.manifest.files)


def test_a_missing_info_key_names_the_file_and_the_key(tiny_highway: Path, tmp_path: Path) -> None:
    copy = _edited(tiny_highway, tmp_path, INFO_PATH, lambda d: d["image"].pop("codec"))
    with pytest.raises(DatasetError, match=r"meta/info\.json: missing key 'image\.codec'"):
        open_dataset(copy)


def test_a_mistyped_manifest_entry_names_the_file_and_the_key(tiny_highway: Path, tmp_path: Path) -> None:
    copy = _edited(tiny_highway, tmp_path, MANIFEST_PATH, lambda d: d["files"][0].update(size="big"))
    with pytest.raises(
        DatasetError, match=r"meta/manifest\.json: key 'files\[0\]\.size' is 'big', expected an integer"
    ):
        open_dataset(copy)


@pytest.mark.parametrize("record", [DatasetInfo, Stats, Provenance, Manifest, Episodes])
def test_each_meta_file_of_a_build_reads_into_its_record_and_writes_back_its_bytes(
    tiny_highway: Path, tmp_path: Path, record: type[MetaRecord]
) -> None:
    path = tiny_highway / record.PATH
    data = pq.read_table(path) if record is Episodes else json.loads(path.read_text())
    (tmp_path / "meta").mkdir()
    write_meta(tmp_path, record.parse(data, path))
    assert (tmp_path / record.PATH).read_bytes() == path.read_bytes()


def test_keys_a_hand_made_dataset_leaves_out_stay_out_when_written(tmp_path: Path) -> None:
    info = {
        "format_version": "2.0", "episodes": 1, "frames": 2, "shards": ["data/train/shard-00000.parquet"],
        "fps": 20, "image": {"height": 8, "width": 8, "channels": 1, "codec": "png"},
        "splits": {"train": {"episodes": 1, "frames": 2}}, "class_histogram": {"train": [2] + [0] * 8},
    }  # fmt: skip
    assert DatasetInfo.parse(info, tmp_path / INFO_PATH).to_json() == info  # fps 20 stays an integer
    provenance = {"recipe_id": "r", "config": {"seed": 1}}
    assert Provenance.parse(provenance, tmp_path / PROVENANCE_PATH).to_json() == provenance


def test_a_mistyped_episode_row_names_the_file_the_row_and_the_key(tiny_highway: Path) -> None:
    table = pq.read_table(tiny_highway / EPISODES_PATH)
    rows = table.to_pylist()
    rows[1]["frames"] = None
    with pytest.raises(
        DatasetError, match=r"episodes\.parquet: key 'rows\[1\]\.frames' is None, expected an"
    ):
        Episodes.parse(pa.Table.from_pylist(rows, schema=table.schema), tiny_highway / EPISODES_PATH)


def test_column_stats_are_typed_and_an_unknown_column_is_named(tiny_highway: Path) -> None:
    ds = open_dataset(tiny_highway)
    stats = ds.column_stats("speed_mps")
    assert stats.count > 0 and stats.std is not None and stats.std >= 0
    with pytest.raises(DatasetError, match=r"meta/stats\.json: no statistics for column 'nope'"):
        ds.column_stats("nope")


def test_decode_image_returns_the_stored_frame_and_names_the_file_when_it_cannot() -> None:
    frame = np.arange(64, dtype=np.uint8).reshape(8, 8)
    ok, png = cv2.imencode(".png", frame)
    assert ok and np.array_equal(decode_image(bytes(png)), frame)
    with pytest.raises(DatasetError, match=r"shard-00001\.parquet: a frame's image bytes do not decode"):
        decode_image(b"not an image", Path("data/shard-00001.parquet"))
