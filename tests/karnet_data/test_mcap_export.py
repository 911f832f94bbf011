"""MCAP export: byte-identical files that Foxglove reads, and a dataset whose version id does not move."""

from __future__ import annotations

import base64
import json
import shutil
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader

from karnet_data.errors import DatasetError
from karnet_data.export.mcap import CAMERA_TOPIC, METADATA_NAME, export_dataset_mcap, write_episode_mcap
from karnet_data.format.dataset import open_dataset
from karnet_data.lineage.manifest import verify
from karnet_data.stages.actions import class_table

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def first_episode(root: Path) -> dict[str, Any]:
    row: dict[str, Any] = open_dataset(root).episodes().to_pylist()[0]
    return row


@pytest.fixture(scope="module")
def exported(tiny_highway: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("mcap") / "drive.mcap"
    return write_episode_mcap(open_dataset(tiny_highway), first_episode(tiny_highway)["episode_id"], out)


def messages(path: Path, topic: str) -> list[tuple[Any, Any, Any]]:
    with path.open("rb") as stream:
        return list(make_reader(stream).iter_messages(topics=[topic]))


def test_two_exports_of_the_same_episode_are_byte_identical(
    tiny_highway: Path, exported: Path, tmp_path: Path
) -> None:
    again = write_episode_mcap(
        open_dataset(tiny_highway), first_episode(tiny_highway)["episode_id"], tmp_path / "b.mcap"
    )
    assert again.read_bytes() == exported.read_bytes()


def _episode_table(root: Path, episode: dict[str, Any], columns: list[str]) -> pa.Table:
    """An episode's rows over its shards (one per split), in time order."""
    return pa.concat_tables([pq.read_table(root / shard, columns=columns) for shard in episode["shards"]])


def test_every_frame_is_one_compressed_image_that_foxglove_recognises(
    tiny_highway: Path, exported: Path
) -> None:
    episode = first_episode(tiny_highway)
    frames = _episode_table(tiny_highway, episode, ["frame_index", "t_ns", "image"]).to_pylist()
    images = messages(exported, CAMERA_TOPIC)
    assert len(images) == episode["frames"] == len(frames)
    schema, channel, _ = images[0]
    assert (schema.name, schema.encoding, channel.message_encoding) == (
        "foxglove.CompressedImage",
        "jsonschema",
        "json",
    )
    for (_, _, message), frame in zip(images, frames, strict=True):
        body = json.loads(message.data)
        assert (message.log_time, message.publish_time, message.sequence) == (
            frame["t_ns"],
            frame["t_ns"],
            frame["frame_index"],
        )
        assert body["timestamp"] == {"sec": frame["t_ns"] // 10**9, "nsec": frame["t_ns"] % 10**9}
        assert body["format"] == "png" and base64.b64decode(body["data"]) == frame["image"]["bytes"]
    assert base64.b64decode(json.loads(images[0][2].data)["data"]).startswith(PNG_MAGIC)


def test_state_channels_carry_the_ekf_states_of_each_frame(tiny_highway: Path, exported: Path) -> None:
    episode = first_episode(tiny_highway)
    rows = _episode_table(tiny_highway, episode, ["ekf_corrected", "ekf_predicted"]).to_pylist()
    for topic, column in (("/ekf/corrected", "ekf_corrected"), ("/ekf/predicted", "ekf_predicted")):
        states = [json.loads(m.data) for _, _, m in messages(exported, topic)]
        assert len(states) == len(rows)
        assert [[s["east_m"], s["north_m"], s["v_east_mps"], s["v_north_mps"]] for s in states] == [
            r[column] for r in rows
        ]
    for topic in ("/imu", "/vehicle", "/gnss", "/align/staleness_ns", "/truth"):
        assert len(messages(exported, topic)) == len(rows), topic


def test_action_messages_name_the_class_with_its_label(exported: Path) -> None:
    labels = {row["class"]: row["label"] for row in class_table()}
    actions = [json.loads(m.data) for _, _, m in messages(exported, "/action")]
    assert actions and all(a["label"] == labels[a["class"]] for a in actions)
    assert set(actions[0]) == {"class", "label", "steering_rad", "accel_mps2"}


def test_metadata_record_names_the_version_and_the_recipe(tiny_highway: Path, exported: Path) -> None:
    ds = open_dataset(tiny_highway)
    with exported.open("rb") as stream:
        reader = make_reader(stream)
        records = list(reader.iter_metadata())
        summary = reader.get_summary()
    assert [r.name for r in records] == [METADATA_NAME]
    meta = records[0].metadata
    assert (meta["version_id"], meta["recipe_id"]) == (ds.version_id, ds.recipe_id)
    assert json.loads(meta["recipe"]) == ds.provenance
    assert summary is not None and {c.compression for c in summary.chunk_indexes} == {"zstd"}


def test_export_into_a_dataset_keeps_its_version_id(tiny_highway: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(tiny_highway, copy)
    paths = export_dataset_mcap(copy)
    ds = open_dataset(copy)
    assert [p.name for p in paths] == [f"{e}.mcap" for e in ds.episodes().column("episode_id").to_pylist()]
    assert ds.version_id == open_dataset(tiny_highway).version_id
    assert {f"mcap/{p.name}" for p in paths} <= {f.path for f in ds.manifest.files}
    assert verify(copy, ds.manifest) == []


def test_an_unknown_episode_is_an_error_naming_the_known_ones(tiny_highway: Path, tmp_path: Path) -> None:
    known = first_episode(tiny_highway)["episode_id"]
    with pytest.raises(DatasetError, match=rf"no episode 'nope' \(its episodes: {known}"):
        write_episode_mcap(open_dataset(tiny_highway), "nope", tmp_path / "x.mcap")
    assert not (tmp_path / "x.mcap").exists()


def test_export_refuses_a_dataset_whose_shard_was_changed(tiny_highway: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(tiny_highway, copy)
    shard = copy / "data" / "train" / "shard-00001.parquet"
    shard.write_bytes(shard.read_bytes() + b"x")
    with pytest.raises(
        DatasetError, match=r"data/train/shard-00001.parquet: .* bytes, .*karnet dataset verify"
    ):
        export_dataset_mcap(copy)
    assert not (copy / "mcap").exists()
