"""The generic ROS bag source: topic maps, stamps, grouping, bad input, real recordings."""

from __future__ import annotations

import pickle
import tracemalloc
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.highlevel import AnyReader, AnyReaderError

from karnet_data.errors import ConfigError, SourceError
from karnet_data.records import Drive, SourceFile, StampSource, sha256_file
from karnet_data.sources import get_source
from karnet_data.sources.rosbag.bag_files import BagFile, drive_ids, find_bag_paths, group_drives
from karnet_data.sources.rosbag.bag_reader import BagSet, raw_header_stamp_ns
from karnet_data.sources.rosbag.camera import decode_compressed
from karnet_data.sources.rosbag.drive import RosbagDrive
from karnet_data.sources.rosbag.signals import smoothed_derivative
from karnet_data.sources.rosbag.source import RosbagSource
from karnet_data.sources.rosbag.stamps import choose_stamps, clean_stream, strictly_increasing
from karnet_data.sources.rosbag.topic_map import (
    STREAM_NAMES,
    Clock,
    TopicMap,
    load_topic_map,
    parse_topic_map,
    topic_map_to_dict,
)
from karnet_data.sources.rosbag.udacity import udacity_topic_map
from tests.karnet_data import bag_factory as bf

CENTER = "/center_camera/image_color/compressed"


def _optional(streams: dict[str, Any]) -> dict[str, Any]:
    return {
        name: {"required": False, **spec} if name in STREAM_NAMES else spec for name, spec in streams.items()
    }


def camera_map(topic: str = CENTER, **streams: Any) -> TopicMap:
    """A partial map: the camera and the given streams, optional unless they say required = true."""
    return parse_topic_map(
        {"name": "test", "camera": {"topics": [topic]}, **_optional(streams)}, partial=True
    )


def signals_only_map(**streams: Any) -> TopicMap:
    data = {"name": "test", "camera": {"topics": ["/none"], "required": False}, **_optional(streams)}
    return parse_topic_map(data, partial=True)


def only_drive(inputs: list[Path], topic_map: TopicMap) -> RosbagDrive:
    drives = RosbagSource(inputs, topic_map).drives()
    assert len(drives) == 1
    drive = drives[0]
    assert isinstance(drive, RosbagDrive)
    return drive


@pytest.fixture(scope="module")
def clean_bag(tmp_path_factory: pytest.TempPathFactory) -> bf.Written:
    return bf.write_drive(tmp_path_factory.mktemp("clean"), bf.BagSpec(duration_s=2.0))


# --- topic maps ---------------------------------------------------------------------------------


def test_topic_map_round_trips_through_its_dict() -> None:
    topic_map = camera_map(
        imu={"topics": ["/imu"], "required": True},
        steering={"topics": [{"topic": "/s", "fields": {"steering_rad": "angle"}}]},
        options={"steering_ratio": 16.0, "imu_axes": ["x", "-y", "-z"]},
    )
    assert parse_topic_map(topic_map_to_dict(topic_map), partial=True) == topic_map


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"camera": {"topics": ["/c"]}, "lidar": {}}, r"unknown key\(s\) lidar; the keys of the top level"),
        ({"imu": {"topics": ["/i"]}}, r"\[camera\] table is required"),
        ({"camera": {"topics": ["/c"]}, "imu": {"topics": []}}, "at least one topic"),
        ({"camera": {"topics": ["/c"]}, "options": {"imu_axes": ["x", "x", "z"]}}, "imu_axes"),
        ({"camera": {"topics": ["/c"]}, "options": {"steering_ratio": 0}}, "steering_ratio"),
        ({"camera": {"topics": ["/c"]}, "imu": {"topics": ["/i"], "clock": "gps"}}, "clock 'gps'"),
        (
            {"camera": {"topics": ["/c"]}, "speed": {"topics": [{"topic": "/v", "fields": {"v": "x"}}]}},
            r"unknown key\(s\) speed\.topics\.fields\.v; the keys of \[speed\.topics\.fields\] are: speed_mps",
        ),
    ],
)
def test_bad_topic_maps_are_config_errors_naming_the_key(data: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_topic_map(data, partial=True)


def test_load_topic_map_names_a_missing_file_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nope\.toml does not exist.*--topic-map"):
        load_topic_map(tmp_path / "nope.toml")
    (tmp_path / "bad.toml").write_text("camera = [")
    with pytest.raises(ConfigError, match=r"bad\.toml is not valid TOML"):
        load_topic_map(tmp_path / "bad.toml")


# --- stamps -------------------------------------------------------------------------------------


def test_receive_time_is_the_recorded_fallback_only_when_all_headers_are_zero() -> None:
    receive = np.array([10, 20, 30], np.int64)
    zero = choose_stamps("imu", np.zeros(3, np.int64), receive, Clock.HEADER, 2.0)
    assert zero.source == StampSource.RECEIVE and list(zero.t_ns) == [10, 20, 30] and zero.valid.all()
    some = choose_stamps("imu", np.array([0, 15, 25], np.int64), receive, Clock.HEADER, 2.0)
    assert some.source == StampSource.HEADER and list(some.valid) == [False, True, True]
    assert some.counts == {"imu_zero_stamp": 1}


def test_a_header_stamp_far_from_the_receive_clock_is_an_outlier() -> None:
    receive = np.arange(0, 10, dtype=np.int64) * 10**8
    header = receive - 5 * 10**6
    header[4] += 3600 * 10**9  # an hour in the future
    choice = choose_stamps("camera", header, receive, Clock.HEADER, 2.0)
    assert choice.counts == {"camera_stamp_outlier": 1} and not choice.valid[4]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(-50, 50), min_size=0, max_size=40))
def test_strictly_increasing_keeps_a_strictly_increasing_subsequence(stamps: list[int]) -> None:
    t = np.array(stamps, np.int64)
    keep, counts = strictly_increasing(t, np.ones(len(t), bool))
    kept = t[keep]
    assert np.all(np.diff(kept) > 0)
    assert counts["duplicate"] + counts["nonmonotonic"] + len(kept) == len(t)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 30), st.floats(allow_nan=True, allow_infinity=False)), max_size=40))
def test_clean_stream_sorts_dedupes_and_drops_nan_with_counts(rows: list[tuple[int, float]]) -> None:
    t = np.array([r[0] for r in rows], np.int64)
    values = np.array([[r[1]] for r in rows], np.float64).reshape(len(rows), 1)
    stream, counts = clean_stream("speed", t, values, StampSource.HEADER)
    assert np.all(np.diff(stream.t_ns) > 0)
    assert np.all(np.isfinite(stream.values))
    dropped = counts.get("speed_nan_dropped", 0) + counts.get("speed_duplicate", 0)
    assert len(stream) + dropped == len(rows)
    assert counts.get("speed_nan_dropped", 0) == int(np.isnan(values).sum())


def test_smoothed_derivative_is_exact_on_a_ramp_and_close_on_a_parabola() -> None:
    rng = np.random.default_rng(1)
    t_s = np.sort(rng.uniform(0, 10, 500))  # irregular stamps
    t_ns = (t_s * 1e9).astype(np.int64)
    t_s = t_ns / 1e9
    inner = (t_s > 0.5) & (t_s < 9.5)
    ramp = smoothed_derivative(t_ns, 3.0 + 2.0 * t_s, 0.5)
    np.testing.assert_allclose(ramp[inner], 2.0, atol=1e-6)
    parabola = smoothed_derivative(t_ns, 3.0 + 0.5 * t_s**2, 0.5)  # dv/dt = t
    np.testing.assert_allclose(parabola[inner], t_s[inner], atol=0.1)


def test_raw_header_stamp_matches_deserialised_header(clean_bag: bf.Written) -> None:
    with AnyReader(clean_bag.paths) as reader:
        conn = next(c for c in reader.connections if c.topic == CENTER)
        for _c, _t, raw in reader.messages([conn]):
            msg = reader.deserialize(raw, conn.msgtype)
            expected = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec  # type: ignore[attr-defined]
            assert raw_header_stamp_ns(raw, ros1=True) == expected


# --- finding bags and grouping drives -----------------------------------------------------------


def _bag(path: str, start_s: float, end_s: float) -> BagFile:
    files = (SourceFile(name=Path(path).name, sha256=path, size=1),)  # a distinct digest per bag
    return BagFile(
        path=path, start_ns=int(start_s * 1e9), end_ns=int(end_s * 1e9), message_count=1, files=files
    )


def test_bags_group_by_folder_then_by_time_overlap_or_adjacency() -> None:
    bags = [
        _bag("/a/x_1.bag", 60, 120),
        _bag("/a/x_0.bag", 0, 61),  # overlaps x_1
        _bag("/a/x_2.bag", 122, 180),  # 2 s after: adjacent
        _bag("/a/y_0.bag", 600, 700),  # a later drive in the same folder
        _bag("/b/x_0.bag", 0, 50),  # another folder
    ]
    groups = group_drives(bags, join_gap_s=5.0)
    assert [[Path(b.path).name for b in g] for g in groups] == [
        ["x_0.bag", "x_1.bag", "x_2.bag"],
        ["y_0.bag"],
        ["x_0.bag"],
    ]
    ids = drive_ids(groups)
    assert ids[0].startswith("x_0-") and ids[1] == "y_0" and len(set(ids)) == 3  # own names only


def test_same_folder_names_get_unique_drive_ids() -> None:
    groups = [[_bag("/p/run/d.bag", 0, 1)], [_bag("/q/run/d.bag", 0, 1)]]
    first, second = drive_ids(groups)
    assert first != second and first.startswith("d-")  # made unique by content, not by folder


def test_a_path_that_does_not_exist_is_a_source_error(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match=r"missing\.bag does not exist; pass a \.bag file"):
        find_bag_paths([tmp_path / "missing.bag"])


def test_an_active_bag_names_the_reindex_fix(tmp_path: Path) -> None:
    active = tmp_path / "drive.bag.active"
    active.write_bytes(b"#ROSBAG V2.0\n")
    with pytest.raises(SourceError, match=r"drive\.bag\.active is an unfinished recording.*rosbag reindex"):
        find_bag_paths([active])
    with pytest.raises(SourceError, match="unfinished recording"):
        find_bag_paths([tmp_path])  # also when found in a folder


def test_a_folder_without_bags_and_a_non_bag_file_are_source_errors(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(SourceError, match=r"no \.bag, \.mcap or ROS2 bag folder found"):
        find_bag_paths([tmp_path])
    with pytest.raises(SourceError, match=r"notes\.txt is not a bag"):
        find_bag_paths([tmp_path / "notes.txt"])


# --- bad bags -----------------------------------------------------------------------------------


def test_an_unindexed_bag_is_a_one_line_error_naming_file_and_fix(
    tmp_path: Path, clean_bag: bf.Written
) -> None:
    bag = tmp_path / "unindexed.bag"
    bag.write_bytes(clean_bag.paths[0].read_bytes())
    bf.unindex(bag)
    with pytest.raises(
        SourceError, match=r"cannot open bag .*unindexed\.bag: .*not indexed.*rosbag reindex"
    ) as err:
        RosbagSource([bag], camera_map()).drives()
    assert "\n" not in str(err.value)


def test_a_truncated_bag_is_a_source_error_naming_the_file(tmp_path: Path, clean_bag: bf.Written) -> None:
    bag = tmp_path / "truncated.bag"
    bag.write_bytes(clean_bag.paths[0].read_bytes()[:100_000])
    with pytest.raises(SourceError, match=r"cannot open bag .*truncated\.bag.*or leave it out"):
        RosbagSource([bag], camera_map()).drives()


def test_open_errors_say_each_fix_once_and_hold_no_python_repr(tmp_path: Path) -> None:
    real = bf.write_drive(tmp_path / "src", bf.BagSpec(duration_s=0.5, extras=False)).paths[0]
    (tmp_path / "cut.bag").write_bytes(real.read_bytes()[:200])  # the index is never reached
    (tmp_path / "empty.bag").write_bytes(b"")
    for name in ("cut.bag", "empty.bag"):
        with pytest.raises(SourceError) as caught:
            RosbagSource([tmp_path / name], camera_map()).drives()
        message = str(caught.value)
        assert message.count("leave it out") == 1, message
        assert "('" not in message and ",)" not in message, message


def test_an_empty_file_is_a_source_error(tmp_path: Path) -> None:
    (tmp_path / "empty.bag").write_bytes(b"")
    with pytest.raises(SourceError, match=r"empty\.bag.*seems to be empty"):
        RosbagSource([tmp_path / "empty.bag"], camera_map()).drives()


def test_a_bag_without_messages_is_left_out_and_alone_is_an_error(
    tmp_path: Path, clean_bag: bf.Written
) -> None:
    empty = bf.write_empty_bag(tmp_path / "empty.bag")
    with pytest.raises(SourceError, match=r"no messages in any input bag \(.*empty\.bag\)"):
        RosbagSource([empty], camera_map()).drives()
    drives = RosbagSource([empty, clean_bag.paths[0]], camera_map()).drives()
    assert [len(d.source_files()) for d in drives] == [1]


def test_missing_required_stream_names_the_drive_bags_and_topics(clean_bag: bf.Written) -> None:
    topic_map = camera_map(gnss={"topics": ["/fix"], "required": True})
    with pytest.raises(SourceError, match=r"no gnss topic \(/fix\); topics found: .*/vehicle/gps/fix"):
        RosbagSource(clean_bag.paths, topic_map).drives()


def test_a_drive_without_a_required_topic_fails_before_any_message_is_read(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    written = bf.write_drive(tmp_path / "no_gnss", bf.BagSpec(duration_s=0.5, gnss_topics=(), extras=False))

    def no_reading(*args: object) -> Iterator[object]:
        raise AssertionError("a message was read before the topics were checked")

    monkeypatch.setattr(BagSet, "messages", no_reading)
    with pytest.raises(SourceError, match=r"no_gnss/.*\.bag\): no gnss topic \(/fix or /vehicle/gps/fix\)"):
        RosbagSource(written.paths, udacity_topic_map()).drives()


def test_missing_camera_is_a_source_error(clean_bag: bf.Written) -> None:
    with pytest.raises(SourceError, match=r"no camera topic \(/front/image\)"):
        RosbagSource(clean_bag.paths, camera_map("/front/image")).drives()


def test_optional_streams_that_are_absent_are_noted_not_filled(clean_bag: bf.Written) -> None:
    topic_map = camera_map(imu={"topics": ["/imu/data"]}, gnss={"topics": ["/fix"]})
    signals = only_drive(clean_bag.paths, topic_map).read_signals()
    assert "imu" not in signals.streams and "gnss" not in signals.streams
    assert signals.notes["imu_topic"] == "absent" and signals.notes["gnss_topic"] == "absent"


def test_a_wrong_field_path_names_topic_and_stream(clean_bag: bf.Written) -> None:
    topic_map = camera_map(
        steering={"topics": [{"topic": "/vehicle/steering_report", "fields": {"steering_rad": "angle"}}]}
    )
    with pytest.raises(SourceError, match=r"topic /vehicle/steering_report .*stream steering"):
        only_drive(clean_bag.paths, topic_map).read_signals()


def test_a_stream_of_unknown_type_without_fields_asks_for_them(clean_bag: bf.Written) -> None:
    topic_map = camera_map(speed={"topics": ["/vehicle/steering_report"]})
    with pytest.raises(SourceError, match=r"names no field for \['speed_mps'\]"):
        only_drive(clean_bag.paths, topic_map).read_signals()


# --- streams and frames -------------------------------------------------------------------------


def test_nan_imu_samples_are_dropped_and_counted_and_swaps_sorted(tmp_path: Path) -> None:
    written = bf.write_drive(tmp_path, bf.BagSpec(duration_s=1.0, imu_nan=(5, 6), imu_swapped=(20, 40)))
    signals = only_drive(written.paths, camera_map(imu={"topics": ["/vehicle/imu/data_raw"]})).read_signals()
    imu = signals.streams["imu"]
    assert signals.counts["imu_nan_dropped"] == 2 and signals.counts["imu_nonmonotonic"] == 2
    assert np.all(np.isfinite(imu.values)) and np.all(np.diff(imu.t_ns) > 0)
    assert len(imu) == len(written.imu_t_ns) - 2
    assert not np.any(imu.values[:, 2] == 0.0)  # nothing filled with zero


def test_camera_faults_are_counted_and_frames_follow_the_stamps(tmp_path: Path) -> None:
    spec = bf.BagSpec(
        duration_s=1.0,
        corrupt_frames=(3,),
        truncated_frames=(4,),
        duplicate_frames=(7,),
        zero_stamp_frames=(9,),
    )
    written = bf.write_drive(tmp_path, spec)
    drive = only_drive(written.paths, camera_map())
    signals = drive.read_signals()
    assert signals.counts == {"camera_zero_stamp": 1, "camera_duplicate": 1}
    frames = list(drive.iter_frames())
    assert [f.t_ns for f in frames] == list(signals.camera_t_ns)
    assert np.all(np.diff(signals.camera_t_ns) > 0)
    broken = [i for i, f in enumerate(frames) if f.image is None]
    assert broken == [3, 4]
    indices = [bf.frame_index_of(f.image) for f in frames if f.image is not None]
    assert indices == [i for i in range(20) if i not in (3, 4, 9)]


def test_decode_compressed_rejects_random_bytes_and_a_cut_jpeg() -> None:
    good = bf.jpeg(bf.frame_bgr(1, 0.0))
    assert decode_compressed(np.frombuffer(good, np.uint8)) is not None
    assert decode_compressed(np.frombuffer(good[: len(good) // 2], np.uint8)) is None
    assert decode_compressed(np.frombuffer(b"\x00" * 100, np.uint8)) is None


def test_all_zero_header_stamps_fall_back_to_receive_time(tmp_path: Path) -> None:
    written = bf.write_drive(tmp_path, bf.BagSpec(duration_s=1.0, all_zero_stamps=True))
    topic_map = camera_map(imu={"topics": ["/vehicle/imu/data_raw"]})
    signals = only_drive(written.paths, topic_map).read_signals()
    assert signals.camera_stamp_source == StampSource.RECEIVE
    assert signals.streams["imu"].stamp_source == StampSource.RECEIVE
    assert signals.notes["imu_stamp_source"] == "receive"
    assert np.all(signals.camera_t_ns > bf.START_NS)


@pytest.mark.parametrize("encoding", ["bgr8", "rgb8", "mono8", "bgra8", "rgba8"])
def test_raw_images_are_converted_to_grey_by_their_encoding(tmp_path: Path, encoding: str) -> None:
    spec = bf.BagSpec(duration_s=0.12, raw_encoding=encoding, raw_row_padding=8, extras=False)
    written = bf.write_drive(tmp_path, spec)
    frame = next(only_drive(written.paths, camera_map("/center_camera/image_color")).iter_frames())
    assert frame.image is not None and frame.image.shape == (bf.HEIGHT, bf.WIDTH)
    assert abs(frame.image[bf.RED_PATCH].mean() - 76) < 2  # a red/blue swap would give 29
    assert abs(frame.image[bf.BLUE_PATCH].mean() - 29) < 2
    assert bf.frame_index_of(frame.image) == 0


def test_bz2_and_lz4_bags_give_the_same_frames_and_signals(tmp_path: Path) -> None:
    frames, signals = [], []
    for compression in ("bz2", "lz4"):
        written = bf.write_drive(tmp_path / compression, bf.BagSpec(duration_s=1.0, compression=compression))
        drive = only_drive(written.paths, camera_map(imu={"topics": ["/vehicle/imu/data_raw"]}))
        signals.append(drive.read_signals())
        frames.append([(f.t_ns, f.image) for f in drive.iter_frames()])
    assert len(frames[0]) == len(frames[1]) == 20
    for (t_a, a), (t_b, b) in zip(*frames, strict=True):
        assert t_a == t_b and a is not None and b is not None and np.array_equal(a, b)
    np.testing.assert_array_equal(signals[0].streams["imu"].values, signals[1].streams["imu"].values)


def test_iter_frames_streams_without_holding_the_frames(tmp_path: Path) -> None:
    written = bf.write_drive(tmp_path, bf.BagSpec(duration_s=6.0, extras=False, compression="lz4"))
    drive = only_drive(written.paths, camera_map())
    drive.read_signals()
    tracemalloc.start()
    count = sum(1 for _ in drive.iter_frames())
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    total = count * bf.WIDTH * bf.HEIGHT
    assert count == 120 and peak < total / 4  # 120 decoded frames would be 37 MB


def test_a_drive_pickles_and_reads_the_same_frames_in_another_process_state(clean_bag: bf.Written) -> None:
    drive = only_drive(clean_bag.paths, camera_map())
    fresh = pickle.loads(pickle.dumps(drive))
    assert isinstance(fresh, Drive)
    first = [f.t_ns for f in fresh.iter_frames()]  # no read_signals before: plans its own pass
    assert first == list(drive.read_signals().camera_t_ns)


def test_the_camera_plan_is_the_same_from_read_signals_or_from_a_camera_only_pass(tmp_path: Path) -> None:
    written = bf.write_drive(tmp_path, bf.BagSpec(duration_s=1.0, duplicate_frames=(4,)))
    alone = only_drive(written.paths, camera_map()).camera_plan  # no read_signals: its own pass
    drive = only_drive(written.paths, camera_map())
    signals = drive.read_signals()
    plan = drive.camera_plan  # filled by read_signals' one pass
    assert alone is not None and plan is not None and not alone.keep.all()
    assert np.array_equal(plan.keep, alone.keep) and np.array_equal(plan.t_ns, alone.t_ns)
    assert [f.t_ns for f in drive.iter_frames()] == list(signals.camera_t_ns) == list(alone.t_ns)


def test_a_drive_without_a_camera_has_no_plan_and_no_frames(clean_bag: bf.Written) -> None:
    speed = {"topics": [{"topic": "/vehicle/steering_report", "fields": {"speed_mps": "speed"}}]}
    drive = only_drive(clean_bag.paths, signals_only_map(speed=speed))
    assert drive.camera_plan is None and list(drive.iter_frames()) == []
    assert len(drive.read_signals().camera_t_ns) == 0 and drive.camera_plan is None


def test_bags_with_different_definitions_of_one_type_are_each_read_with_their_own(tmp_path: Path) -> None:
    old = (bf.MSG_DIR / "SteeringReport.msg").read_text()
    new = old.replace("float32 speed", "float32 speed\nfloat32 steering_wheel_angle_velocity")
    early = bf.write_drive(tmp_path, bf.BagSpec(duration_s=1.0), stem="a_early")
    late = bf.write_drive(
        tmp_path,
        bf.BagSpec(duration_s=1.0, start_ns=bf.START_NS + 10**9, steering_definition=new, seed=1),
        stem="b_late",
    )
    assert early.connections["/vehicle/steering_report"][1] != late.connections["/vehicle/steering_report"][1]
    with pytest.raises(AnyReaderError), AnyReader(early.paths + late.paths) as reader:  # what we avoid
        for conn, _t, raw in reader.messages([c for c in reader.connections if "steering" in c.topic]):
            reader.deserialize(raw, conn.msgtype)
    steering = {
        "topics": [{"topic": "/vehicle/steering_report", "fields": {"steering_rad": "steering_wheel_angle"}}]
    }
    signals = only_drive([tmp_path], camera_map(steering=steering)).read_signals()
    assert len(signals.streams["steering"]) == 100 and len(signals.camera_t_ns) == 40
    assert signals.notes["definitions_differ"] == "dbw_mkz_msgs/msg/SteeringReport"


def test_ros2_bag_folder_mcap_file_and_sqlite_read_through_a_topic_map(tmp_path: Path) -> None:
    topic_map = camera_map("/camera/compressed", imu={"topics": ["/imu"]})
    mcap = bf.write_ros2_drive(tmp_path / "mcap_bag")
    sqlite = bf.write_ros2_drive(tmp_path / "db_bag", "sqlite3")
    for path in (mcap, next(mcap.glob("*.mcap")), sqlite):
        drive = only_drive([path], topic_map)
        assert all(not Path(f.name).is_absolute() and len(f.sha256) == 64 for f in drive.source_files())
        signals = drive.read_signals()
        assert len(signals.camera_t_ns) == 20 and len(signals.streams["imu"]) == 100
        assert [bf.frame_index_of(f.image) for f in drive.iter_frames() if f.image is not None] == list(
            range(20)
        )


def test_describe_rebuilds_the_source_and_detects_a_changed_file(tmp_path: Path) -> None:
    written = bf.write_drive(tmp_path / "d", bf.BagSpec(duration_s=0.5, extras=False))
    source = RosbagSource([tmp_path / "d"], camera_map())
    described = source.describe()
    assert described["files"][0]["sha256"] == sha256_file(written.paths[0])
    located = {sha256_file(p): p for p in written.paths}
    rebuilt = get_source("rosbag", described, located)
    assert [d.drive_id for d in rebuilt.drives()] == [d.drive_id for d in source.drives()]
    written.paths[0].write_bytes(written.paths[0].read_bytes() + b"\0")
    with pytest.raises(SourceError, match=r"is not among the bags read \(changed or missing\)"):
        get_source("rosbag", described, located).drives()


# --- real recordings ----------------------------------------------------------------------------


def test_real_imu_and_gnss_with_bz2_chunks_read_through_a_topic_map(real_fixtures: Path) -> None:
    topic_map = signals_only_map(
        imu={"topics": ["/imu/data"], "required": True},
        gnss={"topics": ["/fix"], "required": True},
        speed={"topics": ["/husky_velocity_controller/odom"]},
    )
    signals = only_drive([real_fixtures / "robot_localization_test1.bag"], topic_map).read_signals()
    imu, gnss = signals.streams["imu"], signals.streams["gnss"]
    assert len(imu) == 11865 and len(gnss) == 989
    assert 42.3 < gnss.column("lat_deg").mean() < 42.4 and -71.2 < gnss.column("lon_deg").mean() < -71.1
    assert 9.0 < imu.column("ay_mps2").mean() < 10.5  # gravity on the Husky IMU's y axis
    assert "derivative" in signals.notes["accel_source"] and len(signals.streams["accel"]) > 3000


def test_real_nonmonotonic_header_stamps_are_sorted_and_counted(real_fixtures: Path) -> None:
    topic_map = signals_only_map(imu={"topics": ["/my_odometry2imu/imu_data"]})
    signals = only_drive([real_fixtures / "robot_localization_test1_v2.bag"], topic_map).read_signals()
    assert signals.counts["imu_nonmonotonic"] == 31
    assert np.all(np.diff(signals.streams["imu"].t_ns) > 0)


@pytest.mark.parametrize(
    "topic", ["/spot/camera/hand_color/image", "/spot/camera/frontleft/image", "/spot/camera/hand_mono/image"]
)
def test_real_raw_and_jpeg_frames_decode_to_the_same_grey_image(real_fixtures: Path, topic: str) -> None:
    raw = only_drive([real_fixtures / "ctu_image_transport_codecs_raw.bag"], camera_map(topic))
    jpg = only_drive(
        [real_fixtures / "ctu_image_transport_codecs_compressed.bag"], camera_map(f"{topic}/compressed")
    )
    (a,), (b,) = list(raw.iter_frames()), list(jpg.iter_frames())
    assert a.t_ns == b.t_ns  # header stamps (2022), not the receive times (2023)
    assert a.image is not None and b.image is not None and a.image.shape == b.image.shape
    assert np.abs(a.image.astype(int) - b.image.astype(int)).mean() < 6  # the JPEG's own error


def test_real_empty_message_definition_fails_only_when_its_topic_is_needed(real_fixtures: Path) -> None:
    bag = real_fixtures / "edge_cases" / "webviz_bag-with-empty-message-definition.bag"
    needed = signals_only_map(
        speed={"topics": [{"topic": "/led_array_status", "fields": {"speed_mps": "x"}}]}
    )
    with pytest.raises(
        SourceError, match=r"led_array_status .*empty message definition.*leave the topic out"
    ):
        only_drive([bag], needed).read_signals()
    unneeded = signals_only_map(imu={"topics": ["/imu"]})
    assert only_drive([bag], unneeded).read_signals().streams == {}


def test_real_lz4_and_bz2_recordings_give_the_same_streams(real_fixtures: Path) -> None:
    speed = {"topics": [{"topic": "/turtle1/pose", "fields": {"speed_mps": "linear_velocity"}}]}
    streams = []
    for name in ("rosbagjs_example-lz4.bag", "rosbagjs_example-bz2.bag"):
        signals = only_drive([real_fixtures / name], signals_only_map(speed=speed)).read_signals()
        assert signals.streams["speed"].stamp_source == StampSource.RECEIVE  # turtlesim/Pose: no header
        streams.append(signals.streams["speed"])
    assert len(streams[0]) == 1344
    np.testing.assert_array_equal(streams[0].t_ns, streams[1].t_ns)
    np.testing.assert_array_equal(streams[0].values, streams[1].values)


def test_real_no_messages_bag_is_an_error(real_fixtures: Path) -> None:
    with pytest.raises(SourceError, match="no messages in any input bag"):
        RosbagSource([real_fixtures / "edge_cases" / "rosbagjs_no-messages.bag"], camera_map()).drives()


def test_real_zero_header_stamp_frame_uses_the_receive_time(real_fixtures: Path) -> None:
    bag = real_fixtures / "edge_cases" / "duckietown_sim_single_compressedimage_zero_stamp.bag"
    drive = only_drive([bag], camera_map("/gym/observations"))
    signals = drive.read_signals()
    assert signals.camera_stamp_source == StampSource.RECEIVE
    (frame,) = list(drive.iter_frames())
    assert frame.t_ns == 1539268786723917961 and frame.image is not None


def test_prefetch_passes_reader_errors_and_stops_its_thread_when_closed() -> None:
    import threading

    from karnet_data.sources.rosbag.bag_reader import prefetched

    def failing() -> Iterator[Any]:
        yield 1
        raise SourceError("bag x.bag is damaged")

    with pytest.raises(SourceError, match="damaged"):
        list(prefetched(failing()))
    endless = prefetched(iter(range(10**9)), depth=4)
    assert next(endless) == 0
    endless.close()
    assert not any(t.name == "bag-prefetch" for t in threading.enumerate())


def _raw_image(encoding: str, pixels: np.ndarray, *, bigendian: int = 0, step: int | None = None) -> Any:
    from types import SimpleNamespace

    height, width = pixels.shape[:2]
    rows = pixels.reshape(height, -1).view(np.uint8)
    step = step or rows.shape[1]
    data = np.zeros((height, step), np.uint8)
    data[:, : rows.shape[1]] = rows
    return SimpleNamespace(
        encoding=encoding,
        height=height,
        width=width,
        step=step,
        is_bigendian=bigendian,
        data=data.reshape(-1),
    )


def test_sixteen_bit_images_honour_is_bigendian() -> None:
    from karnet_data.sources.rosbag.camera import decode_raw

    value = np.full((2, 3), 0x1234, np.uint16)
    little = decode_raw(_raw_image("mono16", value.astype("<u2")), "test")
    big = decode_raw(_raw_image("16UC1", value.astype(">u2"), bigendian=1, step=8), "test")
    assert little is not None and big is not None
    assert little.tolist() == big.tolist() == [[0x12] * 3] * 2


def test_an_unsupported_encoding_names_it_and_a_short_buffer_is_corrupt() -> None:
    from karnet_data.sources.rosbag.camera import decode_raw

    with pytest.raises(SourceError, match=r"image encoding 'bayer_rggb8' is not supported"):
        decode_raw(_raw_image("bayer_rggb8", np.zeros((2, 2), np.uint8)), "bag x.bag: topic /cam")
    short = _raw_image("rgb8", np.zeros((4, 4, 3), np.uint8))
    short.data = short.data[:10]
    assert decode_raw(short, "test") is None
