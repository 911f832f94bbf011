"""Format 2 opens natively: `datasets.load_dataset` with splits and images, DuckDB, and the upgrade."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from karnet_data import FORMAT_VERSION
from karnet_data.build.upgrade import upgrade_dataset
from karnet_data.errors import DatasetError
from karnet_data.format.dataset import open_dataset
from karnet_data.format.schema import CLASS_NAMES, FRAME_SCHEMA
from karnet_data.lineage.manifest import verify
from karnet_data.stages.actions import class_table
from tests.karnet_data.format1 import write_format1

# The README's DuckDB example (/work/notes/readme_duckdb.md), with DIR filled in.
DUCKDB_QUERY = (
    "SELECT action_class, count(*) FROM read_parquet('{root}/data/**/*.parquet') GROUP BY 1 ORDER BY 1"
)


def test_class_names_are_the_class_tables_labels() -> None:
    assert list(CLASS_NAMES) == [row["label"] for row in class_table()]


def test_shards_carry_the_hugging_face_features_of_every_column(tiny_highway: Path) -> None:
    shard = open_dataset(tiny_highway).shard_paths()[0]
    features = json.loads(pq.read_schema(shard).metadata[b"huggingface"])["info"]["features"]
    assert list(features) == FRAME_SCHEMA.names
    assert features["image"] == {"_type": "Image"}
    assert features["action_class"] == {"names": list(CLASS_NAMES), "_type": "ClassLabel"}
    assert features["ekf_corrected"] == {
        "feature": {"dtype": "float64", "_type": "Value"}, "length": 4, "_type": "List"
    }  # fmt: skip


def test_load_dataset_gives_three_splits_of_decoded_images_offline(
    tiny_highway: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    datasets = pytest.importorskip("datasets")
    loaded = datasets.load_dataset(str(tiny_highway), cache_dir=str(tmp_path / "cache"))
    info = open_dataset(tiny_highway).info
    assert sorted(loaded) == ["test", "train", "validation"]
    assert {s: loaded[s].num_rows for s in loaded} == {s: info.splits[s].frames for s in loaded}
    assert sum(loaded[s].num_rows for s in loaded) == info.frames
    train = loaded["train"]
    assert isinstance(train.features["image"], datasets.Image)
    assert train.features["action_class"].names == list(CLASS_NAMES)
    image = train[0]["image"]
    assert (image.mode, image.size) == ("L", (256, 256))
    assert set(loaded["validation"]["split"]) == {"validation"}


def test_duckdb_counts_every_frame(tiny_highway: Path) -> None:
    duckdb = pytest.importorskip("duckdb")
    rows = duckdb.sql(DUCKDB_QUERY.format(root=tiny_highway)).fetchall()
    info = open_dataset(tiny_highway).info
    assert sum(n for _, n in rows) == info.frames
    assert [n for _, n in rows] == [
        n for n in map(sum, zip(*info.class_histogram.values(), strict=True)) if n
    ]


@pytest.fixture(scope="module")
def format1(tiny_highway: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_format1(tiny_highway, tmp_path_factory.mktemp("v1") / "old")


def test_a_format_1_dataset_is_refused_with_the_upgrade_command(format1: Path) -> None:
    with pytest.raises(
        DatasetError, match=rf"format version '1.0'.*`karnet dataset upgrade {format1} --out NEW`"
    ):
        open_dataset(format1)


def test_a_newer_format_asks_to_upgrade_karnet(tiny_highway: Path, tmp_path: Path) -> None:
    newer = tmp_path / "newer"
    (newer / "meta").mkdir(parents=True)
    info = json.loads((tiny_highway / "meta/info.json").read_text())
    (newer / "meta/info.json").write_text(json.dumps({**info, "format_version": "3.0"}))
    with pytest.raises(DatasetError, match=r"format version 3.0, newer than the 2.0 .*upgrade karnet"):
        open_dataset(newer)


def test_upgrading_a_format_1_dataset_gives_the_dataset_a_build_writes(
    format1: Path, tiny_highway: Path, tmp_path: Path
) -> None:
    result = upgrade_dataset(format1, tmp_path / "new")
    ds = open_dataset(tmp_path / "new")
    assert verify(ds.root, ds.manifest) == []
    assert ds.info.format_version == FORMAT_VERSION and ds.info.frames == result.frames
    # the same rows through the same writer: the fresh build's files and version id, byte for byte
    assert ds.info.shards == open_dataset(tiny_highway).info.shards
    assert ds.version_id == open_dataset(tiny_highway).version_id
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no temporary folder left


def test_upgrade_refuses_a_dataset_of_the_current_format(tiny_highway: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"format version '2.0'.*needs no upgrade"):
        upgrade_dataset(tiny_highway, tmp_path / "new")
