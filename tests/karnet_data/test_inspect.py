"""`karnet_data.sources.rosbag.inspect`: topics, counts, rates, spans, preset matches and the starter topic map."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from karnet_data.errors import ConfigError, SourceError
from karnet_data.sources.rosbag.bag_reader import BagSet
from karnet_data.sources.rosbag.inspect import inspect_bags, starter_topic_map
from karnet_data.sources.rosbag.source import RosbagSource
from karnet_data.sources.rosbag.topic_map import parse_topic_map
from karnet_data.sources.rosbag.udacity import udacity_topic_map
from tests.karnet_data import bag_factory as bf


@pytest.fixture(scope="module")
def udacity_bags(tmp_path_factory: pytest.TempPathFactory) -> bf.Written:
    spec = bf.BagSpec(duration_s=2.0, split="sensor", gnss_topics=("/vehicle/gps/fix", "/fix"), twist=True)
    return bf.write_drive(tmp_path_factory.mktemp("inspect") / "drive", spec)


def test_report_lists_topics_types_counts_rates_and_span(udacity_bags: bf.Written) -> None:
    report = inspect_bags(udacity_bags.paths, udacity_topic_map())
    assert [b.kind for b in report.bags] == ["ros1", "ros1"]
    topics = {t.topic: t for bag in report.bags for t in bag.topics}
    camera = topics["/center_camera/image_color/compressed"]
    assert camera.msgtype == "sensor_msgs/msg/CompressedImage" and camera.count == 40
    assert camera.rate_hz is not None and 19.5 < camera.rate_hz < 20.5
    imu = topics["/vehicle/imu/data_raw"]
    assert imu.rate_hz is not None and 99 < imu.rate_hz < 101 and imu.definition == "embedded"
    assert all(b.compression == "lz4" and 1.9 < b.duration_s < 2.1 for b in report.bags)


def test_report_groups_the_split_bags_into_one_drive(udacity_bags: bf.Written) -> None:
    report = inspect_bags([udacity_bags.paths[0].parent], udacity_topic_map())
    ((drive_id, files),) = report.drives
    assert drive_id == "2016-11-18-10-00-00_camera"  # the first bag's own name, not its folder's
    assert sorted(files) == sorted(str(p) for p in udacity_bags.paths)


def test_report_says_which_preset_topics_were_found(udacity_bags: bf.Written) -> None:
    matches = {m.stream: m for m in inspect_bags(udacity_bags.paths, udacity_topic_map()).matches}
    assert matches["camera (center)"].found == "/center_camera/image_color/compressed"
    assert matches["camera (left)"].found is None and not matches["camera (left)"].required
    assert matches["gnss"].found == "/fix" and matches["speed"].found == "/vehicle/twist"
    assert matches["accel"].found == "/vehicle/brake_info_report"


def test_starter_map_parses_and_picks_what_the_preset_picks(udacity_bags: bf.Written) -> None:
    report = inspect_bags(udacity_bags.paths, udacity_topic_map())
    text = starter_topic_map(report.topic_types())
    topic_map = parse_topic_map(tomllib.loads(text))
    assert topic_map.camera.topics[0] == "/center_camera/image_color/compressed"
    assert [t.topic for t in topic_map.streams["gnss"].topics] == ["/fix", "/vehicle/gps/fix"]
    assert topic_map.streams["steering"].topics[0].fields == {"steering_rad": "steering_wheel_angle"}
    assert topic_map.streams["speed"].topics[0].topic == "/vehicle/twist"
    signals = RosbagSource(udacity_bags.paths, topic_map).drives()[0].read_signals()
    assert {"imu", "gnss", "steering", "speed", "accel"} <= set(signals.streams)


def test_starter_map_for_bags_without_vehicle_topics_comments_them_out() -> None:
    text = starter_topic_map({"/cam/image": "sensor_msgs/msg/Image", "/gps": "sensor_msgs/msg/NavSatFix"})
    topic_map = parse_topic_map(tomllib.loads(text), partial=True)
    assert topic_map.camera.topics == ("/cam/image",) and set(topic_map.streams) == {"gnss"}
    assert "# [[steering.topics]]  # nothing found; required, as the action class" in text
    assert "# [[accel.topics]]  # nothing found; optional: leave out to derive it from speed" in text


def test_a_starter_map_left_incomplete_is_refused_naming_the_missing_table() -> None:
    text = starter_topic_map({"/cam/image": "sensor_msgs/msg/Image", "/gps": "sensor_msgs/msg/NavSatFix"})
    with pytest.raises(ConfigError, match=r"a \[imu\] table is required: the EKF predicts with the IMU"):
        parse_topic_map(tomllib.loads(text))


def test_inspecting_a_missing_path_is_a_source_error(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="does not exist"):
        inspect_bags([tmp_path / "gone.bag"], udacity_topic_map())


def test_real_edge_cases_are_reported_not_fatal(real_fixtures: Path) -> None:
    report = inspect_bags([real_fixtures / "edge_cases"], udacity_topic_map())
    by_name = {Path(b.path).name: b for b in report.bags}
    assert by_name["rosbagjs_no-messages.bag"].message_count == 0
    (empty_def,) = by_name["webviz_bag-with-empty-message-definition.bag"].topics
    assert empty_def.definition == "empty" and empty_def.count == 14
    unsorted = by_name["rosbagjs_example-unsorted-chunks.bag"]
    assert unsorted.topics[0].count == 3 and unsorted.duration_s == pytest.approx(2.0, abs=1e-6)


def test_real_unsorted_chunks_read_back_in_time_order(real_fixtures: Path) -> None:
    path = real_fixtures / "edge_cases" / "rosbagjs_example-unsorted-chunks.bag"
    with BagSet([str(path)]) as bags:
        (conns,) = bags.topics().values()
        times = [m.receive_ns for m in bags.messages(conns)]
    assert times == sorted(times) and len(times) == 3


def test_real_compression_is_named(real_fixtures: Path) -> None:
    report = inspect_bags(
        [real_fixtures / "robot_localization_test1.bag", real_fixtures / "rosbagjs_example-lz4.bag"],
        udacity_topic_map(),
    )
    assert [b.compression for b in report.bags] == ["bz2", "lz4"]


def write_json_mcap(path: Path, messages: int = 3) -> Path:
    """An MCAP as karnet exports it: profile "" and JSON messages (no ROS profile)."""
    from mcap.writer import Writer

    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="test")
        schema = writer.register_schema(name="karnet.Frame", encoding="jsonschema", data=b"{}")
        channel = writer.register_channel(topic="/karnet/frame", message_encoding="json", schema_id=schema)
        for i in range(messages):
            t_ns = 1_000_000_000 + i * 50_000_000
            writer.add_message(channel, log_time=t_ns, data=b"{}", publish_time=t_ns)
        writer.finish()  # type: ignore[no-untyped-call]
    return path


def test_a_karnet_mcap_export_is_listed_from_its_summary_not_refused(tmp_path: Path) -> None:
    export = write_json_mcap(tmp_path / "episode.mcap")
    report = inspect_bags([export], udacity_topic_map())
    assert report.bags == [] and report.drives == []
    (listed,) = report.not_ros
    assert listed.kind == "mcap, profile ''" and listed.message_count == 3
    (topic,) = listed.topics
    assert (topic.topic, topic.msgtype, topic.count) == ("/karnet/frame", "karnet.Frame (json)", 3)
    assert topic.rate_hz is not None and abs(topic.rate_hz - 20.0) < 1e-9
