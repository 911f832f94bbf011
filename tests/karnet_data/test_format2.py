"""Format 2 opens natively: `datasets.load_dataset` with splits and images, DuckDB, and the upgrade."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from karnet_data import FORMAT_VERSION
from karnet_data.build.upgrade import upgrade_dataset
from karnet_data.errors import DatasetError
from karnet_data.format.dataset import open_dataset
from karnet_data.format.metadata import write_meta
from karnet_data.format.schema import CLASS_NAMES, COMMAND_NAMES, FRAME_SCHEMA, INFO_PATH, MANIFEST_PATH
from karnet_data.lineage.manifest import build_manifest, verify
from karnet_data.stages.actions import class_table
from karnet_data.stages.targets import Command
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


def test_command_names_are_the_commands_of_the_waypoint_network() -> None:
    assert list(COMMAND_NAMES) == [c.name.lower() for c in Command]


def test_info_lists_shape_names_and_unit_of_every_column(tiny_highway: Path) -> None:
    columns = {c["name"]: c for c in json.loads((tiny_highway / INFO_PATH).read_text())["schema"]}
    assert list(columns) == FRAME_SCHEMA.names
    assert columns["ego_corrected"] | {"nullable": None} == {
        "name": "ego_corrected", "type": "fixed_size_list<item: double>[4]", "nullable": None, "shape": [4],
        "names": ["speed_mps", "accel_long_mps2", "accel_lat_mps2", "yaw_rate_radps"],
        "unit": ["m/s", "m/s^2", "m/s^2", "rad/s"],
    }  # fmt: skip
    assert (columns["steering_rad"]["shape"], columns["steering_rad"]["unit"]) == ([], "rad")
    assert (columns["imu_wz_radps"]["unit"], columns["t_ns"]["unit"], columns["gnss_lat_deg"]["unit"]) == (
        "rad/s", "ns", "deg"
    )  # fmt: skip
    assert columns["command"]["names"] == list(COMMAND_NAMES) and columns["command"]["type"] == "int64"
    assert columns["action_class"]["names"] == list(CLASS_NAMES)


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
    assert train.features["command"].names == list(COMMAND_NAMES)  # format 2.1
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
    with pytest.raises(
        DatasetError, match=rf"format version 3.0, newer than the {FORMAT_VERSION} .*upgrade karnet"
    ):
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
    with pytest.raises(DatasetError, match=rf"format version '{FORMAT_VERSION}'.*needs no upgrade"):
        upgrade_dataset(tiny_highway, tmp_path / "new")


def _as_format_2_0(new: Path, old: Path) -> Path:
    """`new` as karnet wrote format 2.0: `command` int8 with no names, the column table of name, type and
    nullable only, its own manifest."""
    shutil.copytree(new, old)
    info = json.loads((old / INFO_PATH).read_text())
    command = FRAME_SCHEMA.get_field_index("command")
    features = json.loads(FRAME_SCHEMA.metadata[b"huggingface"])
    features["info"]["features"]["command"] = {"dtype": "int8", "_type": "Value"}
    schema = FRAME_SCHEMA.set(command, pa.field("command", pa.int8())).with_metadata(
        {"karnet.format_version": "2.0", "huggingface": json.dumps(features)}
    )
    for relpath in info["shards"]:
        pq.write_table(pq.read_table(old / relpath).cast(schema), old / relpath)
    info["format_version"] = "2.0"
    info["schema"] = [
        {
            "name": c["name"],
            "type": "int8" if c["name"] == "command" else c["type"],
            "nullable": c["nullable"],
        }
        for c in info["schema"]
    ]
    (old / INFO_PATH).write_text(json.dumps(info))
    (old / MANIFEST_PATH).unlink()
    write_meta(old, dataclasses.replace(build_manifest(old), format_version="2.0"))
    return old


def test_upgrading_a_format_2_0_dataset_gives_the_dataset_a_build_writes(
    tiny_highway: Path, tmp_path: Path
) -> None:
    old = _as_format_2_0(tiny_highway, tmp_path / "old")
    assert open_dataset(old).info.format_version == "2.0"  # 2.0 still opens: the same major
    assert pq.read_schema(open_dataset(old).shard_paths()[0]).field("command").type == pa.int8()
    result = upgrade_dataset(old, tmp_path / "new")
    ds = open_dataset(tmp_path / "new")
    assert verify(ds.root, ds.manifest) == [] and ds.info.format_version == FORMAT_VERSION
    assert pq.read_schema(ds.shard_paths()[0]).field("command").type == pa.int64()
    assert result.version_id == open_dataset(tiny_highway).version_id  # byte for byte a fresh build's
