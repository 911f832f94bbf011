"""MCAP export: byte-identical files that Foxglove reads (its own messages decoded with Foxglove's published
schema classes), the drive as transforms, poses and GNSS fixes, and a dataset whose version id does not move."""

from __future__ import annotations

import itertools
import json
import math
import shutil
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from google.protobuf import descriptor_pool, message_factory
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.reader import make_reader

from karnet_data.errors import DatasetError
from karnet_data.export.mcap import (
    CAMERA_TOPIC,
    CAR_FRAME_ID,
    COMPRESSED_IMAGE_SCHEMA,
    GNSS_TOPIC,
    METADATA_NAME,
    MIN_HEADING_SPEED_MPS,
    POSE_TOPIC,
    TRANSFORM_TOPIC,
    WORLD_FRAME_ID,
    export_dataset_mcap,
    gnss_fixes,
    headings,
    write_episode_mcap,
)
from karnet_data.format.dataset import open_dataset
from karnet_data.lineage.manifest import verify
from karnet_data.stages.actions import class_table
from karnet_data.stages.align import AlignMethod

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
        "protobuf",
        "protobuf",
    )
    for (_, _, message), frame in zip(images, frames, strict=True):
        body = CompressedImage.FromString(message.data)  # Foxglove's published class
        assert (message.log_time, message.publish_time, message.sequence) == (
            frame["t_ns"],
            frame["t_ns"],
            frame["frame_index"],
        )
        assert (body.timestamp.seconds, body.timestamp.nanos) == (
            frame["t_ns"] // 10**9,
            frame["t_ns"] % 10**9,
        )
        assert body.format == "png" and body.data == frame["image"]["bytes"]
    assert CompressedImage.FromString(images[0][2].data).data.startswith(PNG_MAGIC)


def test_state_channels_carry_the_ekf_states_of_each_frame(tiny_highway: Path, exported: Path) -> None:
    episode = first_episode(tiny_highway)
    rows = _episode_table(tiny_highway, episode, ["ekf_corrected", "ekf_predicted"]).to_pylist()
    for topic, column in (("/ekf/corrected", "ekf_corrected"), ("/ekf/predicted", "ekf_predicted")):
        states = [json.loads(m.data) for _, _, m in messages(exported, topic)]
        assert len(states) == len(rows)
        assert [[s["east_m"], s["north_m"], s["v_east_mps"], s["v_north_mps"]] for s in states] == [
            r[column] for r in rows
        ]
    for topic in ("/imu", "/vehicle", "/align/staleness_ns", "/truth", TRANSFORM_TOPIC, POSE_TOPIC):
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


# --- the drive in the 3D and Map panels: Foxglove's published schemas -----------------------------


def _yaw(rotation: Any) -> float:
    assert (rotation.x, rotation.y) == (0.0, 0.0)  # a turn about z (up) only
    assert math.isclose(rotation.z**2 + rotation.w**2, 1.0, rel_tol=1e-12)
    return 2.0 * math.atan2(rotation.z, rotation.w)


def _same_angle(a: float, b: float) -> bool:
    return abs(math.remainder(a - b, math.tau)) < 1e-9


def test_frame_transforms_and_poses_follow_the_ekf_track_in_a_fixed_enu_frame(
    tiny_highway: Path, exported: Path
) -> None:
    rows = _episode_table(tiny_highway, first_episode(tiny_highway), ["t_ns", "ekf_corrected"]).to_pylist()
    transforms = messages(exported, TRANSFORM_TOPIC)
    poses = messages(exported, POSE_TOPIC)
    assert {(s.name, s.encoding, c.message_encoding) for s, c, _ in transforms + poses} == {
        ("foxglove.FrameTransform", "protobuf", "protobuf"),
        ("foxglove.PoseInFrame", "protobuf", "protobuf"),
    }
    heading = headings([r["ekf_corrected"] for r in rows])
    for (_, _, tf), (_, _, pm), row, yaw in zip(transforms, poses, rows, heading, strict=True):
        transform, pose = FrameTransform.FromString(tf.data), PoseInFrame.FromString(pm.data)
        assert tf.log_time == pm.log_time == row["t_ns"]
        assert (transform.parent_frame_id, transform.child_frame_id) == (WORLD_FRAME_ID, CAR_FRAME_ID)
        assert pose.frame_id == WORLD_FRAME_ID
        east, north, v_east, v_north = row["ekf_corrected"]
        for position in (transform.translation, pose.pose.position):
            assert (position.x, position.y, position.z) == (east, north, 0.0)
        assert transform.rotation == pose.pose.orientation
        assert _same_angle(_yaw(transform.rotation), yaw)
        if math.hypot(v_east, v_north) >= MIN_HEADING_SPEED_MPS:
            assert _same_angle(yaw, math.atan2(v_north, v_east))  # the car points along its velocity


def test_gnss_is_one_location_fix_per_fix_at_its_time_with_the_recipes_covariance(
    tiny_highway: Path, exported: Path
) -> None:
    columns = ["t_ns", "gnss_lat_deg", "gnss_lon_deg", "stale_gnss_ns"]
    rows = _episode_table(tiny_highway, first_episode(tiny_highway), columns).to_pylist()
    ekf = open_dataset(tiny_highway).provenance["config"]["ekf"]
    assert open_dataset(tiny_highway).provenance["config"]["align"]["gnss"]["method"] == "previous"
    # under previous alignment each frame took the fix at t - staleness: those times, each once
    expected = sorted(
        {r["t_ns"] - r["stale_gnss_ns"]: (r["gnss_lat_deg"], r["gnss_lon_deg"]) for r in rows}.items()
    )
    fixes = messages(exported, GNSS_TOPIC)
    assert 1 < len(fixes) < len(rows)  # 1 Hz fixes under 20 Hz frames, not one per frame
    assert [m.log_time for _, _, m in fixes] == [t for t, _ in expected]
    gnss_hz = open_dataset(tiny_highway).provenance["source"]["sensors"]["gnss_hz"]
    times = [m.log_time for _, _, m in fixes]
    assert {b - a for a, b in itertools.pairwise(times)} == {round(10**9 / gnss_hz)}  # the sensor's rate
    assert [m.sequence for _, _, m in fixes] == list(range(len(fixes)))
    h, v = ekf["gnss_sigma_m"] ** 2, ekf["gnss_vertical_sigma_m"] ** 2
    for (schema, _, message), (t_ns, (lat, lon)) in zip(fixes, expected, strict=True):
        fix = LocationFix.FromString(message.data)
        assert schema.name == "foxglove.LocationFix"
        assert fix.timestamp.seconds * 10**9 + fix.timestamp.nanos == t_ns
        assert (fix.latitude, fix.longitude) == (lat, lon)
        assert list(fix.position_covariance) == [h, 0, 0, 0, h, 0, 0, 0, v]  # ENU, row-major
        assert fix.position_covariance_type == LocationFix.PositionCovarianceType.APPROXIMATED
    with exported.open("rb") as stream:
        log_times = [m.log_time for _, _, m in make_reader(stream).iter_messages()]
    assert log_times == sorted(log_times)  # a fix is written between the frames around it


def test_every_foxglove_channel_decodes_from_the_schema_in_the_file_alone(exported: Path) -> None:
    """What Foxglove does: build each message class from the file's FileDescriptorSet, then decode."""
    published = {
        c.DESCRIPTOR.full_name: c for c in (CompressedImage, FrameTransform, PoseInFrame, LocationFix)
    }
    seen = set()
    with exported.open("rb") as stream:
        for schema, _, message in make_reader(stream).iter_messages():
            if schema.encoding != "protobuf":
                continue
            pool = descriptor_pool.DescriptorPool()
            for file in FileDescriptorSet.FromString(schema.data).file:
                pool.Add(file)
            kind = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            decoded = kind.FromString(message.data)
            assert (
                decoded.SerializeToString()
                == published[schema.name].FromString(message.data).SerializeToString()
            )
            seen.add(schema.name)
    assert seen == set(published)


def test_the_json_compressed_image_schema_has_the_published_fields() -> None:
    assert set(COMPRESSED_IMAGE_SCHEMA["properties"]) == {f.name for f in CompressedImage.DESCRIPTOR.fields}


S = 1_000_000_000


def test_gnss_fixes_recovers_fix_times_under_nearest_alignment() -> None:
    fix_times = [0, S, 2 * S]
    frames = list(range(S // 10, 2 * S, S // 20))  # 20 Hz from 0.1 s to 1.95 s
    values = [(37.0 + k, -122.0, 10.0) for k in range(3)]
    nearest = [min(range(3), key=lambda k: abs(t - fix_times[k])) for t in frames]
    fixes = gnss_fixes(
        frames,
        [values[k] for k in nearest],
        [abs(t - fix_times[k]) for t, k in zip(frames, nearest, strict=True)],
        AlignMethod.NEAREST,
    )
    assert [(f.t_ns, f.latitude_deg) for f in fixes] == [(0, 37.0), (S, 38.0), (2 * S, 39.0)]


def test_gnss_fixes_skips_frames_without_a_fix_and_places_interpolated_values_at_the_frame() -> None:
    t_ns = [0, 50, 100]
    gnss = [(1.0, 2.0, None), (None, None, None), (1.5, 2.5, 3.0)]
    fixes = gnss_fixes(t_ns, gnss, [10, None, 20], AlignMethod.LINEAR)
    assert [(f.t_ns, f.latitude_deg, f.altitude_m) for f in fixes] == [(0, 1.0, 0.0), (100, 1.5, 3.0)]
    assert [f.t_ns for f in gnss_fixes(t_ns, gnss, [10, None, 20], AlignMethod.PREVIOUS)] == [-10, 80]


def test_headings_hold_while_slow_and_start_from_the_first_motion() -> None:
    # [east, north, v_east, v_north]: slow north, no state, north at 2 m/s, west at 3 m/s, slow east
    states = [[0.0, 0.0, 0.0, 0.1], None, [0.0, 0.0, 0.0, 2.0], [0.0, 0.0, -3.0, 0.0], [0.0, 0.0, 0.1, 0.0]]
    assert headings(states) == [math.pi / 2, math.pi / 2, math.pi / 2, math.pi, math.pi]
    assert headings([[0.0, 0.0, 0.0, 0.0]]) == [0.0]  # never moves: east
