"""Typed meta files and the one image decoder: a damaged file is an error naming the file and the key."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from karnet_data.errors import DatasetError
from karnet_data.format.dataset import open_dataset
from karnet_data.format.images import decode_image
from karnet_data.format.schema import INFO_PATH, MANIFEST_PATH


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
