"""The Udacity preset: topic choices, units and the known traps of the real bags."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from karnet_data.errors import ConfigError, SourceError
from karnet_data.records import (
    GNSS_COLUMNS,
    IMU_COLUMNS,
    IMU_ORIENTATION_COLUMNS,
    DriveSignals,
    StampSource,
    sha256_file,
)
from karnet_data.sources import get_source
from karnet_data.sources.rosbag.drive import RosbagDrive
from karnet_data.sources.rosbag.udacity import STEERING_RATIO, UdacitySource, udacity_topic_map
from tests.karnet_data import bag_factory as bf

# ROS1 MD5s of the dbw_mkz_msgs types as reference/udacity.md lists them.
UDACITY_MD5 = {
    "/vehicle/steering_report": "25bf2c220d904531d8bc16ab5271325d",
    "/vehicle/throttle_report": "a7fd7b93c8549e83c319e38a18f6dbdc",
    "/vehicle/brake_report": "a306c167d365176ae6159e3c4e3f3197",
    "/vehicle/gear_report": "f33342dfeb80c29d8fe4b31e22519594",
    "/vehicle/brake_info_report": "fc88af128b5b3213ea25ab325a9b3bbb",
}
GEAR_REPORT = b"6\x1c\x00\x00\xa8\x93/X\x84\xb1\x05\x00\x00\x00\x00\x00\x04\x00\x01\x00"


def only_drive(source: UdacitySource) -> RosbagDrive:
    (drive,) = source.drives()
    assert isinstance(drive, RosbagDrive)
    return drive


@pytest.fixture(scope="module")
def drive_2016(tmp_path_factory: pytest.TempPathFactory) -> tuple[bf.Written, RosbagDrive, DriveSignals]:
    written = bf.write_drive(tmp_path_factory.mktemp("u2016"), bf.BagSpec(duration_s=3.0))
    drive = only_drive(UdacitySource(written.paths))
    return written, drive, drive.read_signals()


def t_s(t_ns: np.ndarray) -> np.ndarray:
    return (t_ns - bf.START_NS) / 1e9


def test_the_preset_map_holds_the_udacity_facts() -> None:
    topic_map = udacity_topic_map()
    assert topic_map.options.steering_ratio == STEERING_RATIO == 14.8
    assert [t.topic for t in topic_map.streams["gnss"].topics] == ["/fix", "/vehicle/gps/fix"]
    assert [t.topic for t in topic_map.streams["imu"].topics] == ["/vehicle/imu/data_raw", "/imu/data"]
    assert sorted(topic_map.camera.choices) == ["center", "left", "right"]
    with pytest.raises(ConfigError, match=r"camera 'rear' is not in topic map 'udacity'; use one of"):
        udacity_topic_map("rear")


def test_generated_connections_carry_the_md5s_of_the_real_bags(
    drive_2016: tuple[bf.Written, RosbagDrive, DriveSignals],
) -> None:
    written, _, _ = drive_2016
    for topic, md5 in UDACITY_MD5.items():
        assert written.connections[topic][1] == md5, topic


def test_gear_report_raw_bytes_deserialise_as_stated() -> None:
    store = get_typestore(Stores.ROS1_NOETIC)
    for name in ("Gear", "GearReport"):
        text = (bf.MSG_DIR / f"{name}.msg").read_text()
        store.register(get_types_from_msg(text, f"dbw_mkz_msgs/msg/{name}"))
    msg = store.deserialize_ros1(GEAR_REPORT, "dbw_mkz_msgs/msg/GearReport")
    assert msg.header.seq == 7222  # type: ignore[attr-defined]
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1479513000, 373124)  # type: ignore[attr-defined]
    assert msg.header.frame_id == ""  # type: ignore[attr-defined]
    assert (msg.state.gear, msg.cmd.gear, msg.override, msg.fault_bus) == (4, 0, True, False)  # type: ignore[attr-defined]


def test_camera_stamps_are_header_stamps_and_frames_follow_them(
    drive_2016: tuple[bf.Written, RosbagDrive, DriveSignals],
) -> None:
    written, drive, signals = drive_2016
    np.testing.assert_array_equal(signals.camera_t_ns, written.camera_t_ns["center"])
    assert signals.camera_stamp_source == StampSource.HEADER
    intervals_ms = np.diff(signals.camera_t_ns) / 1e6
    assert intervals_ms.min() >= 43 and intervals_ms.max() <= 57
    frames = list(drive.iter_frames())
    assert [f.t_ns for f in frames] == list(signals.camera_t_ns)
    assert [bf.frame_index_of(f.image) for f in frames if f.image is not None] == list(range(len(frames)))
    assert (
        frames[0].image is not None
        and frames[0].image.shape == (480, 640)
        and frames[0].image.dtype == np.uint8
    )


def test_signals_follow_the_known_trajectory_in_si_units(
    drive_2016: tuple[bf.Written, RosbagDrive, DriveSignals],
) -> None:
    _, _, signals = drive_2016
    tr = bf.TRAJECTORY
    steering, speed, accel = (signals.streams[n] for n in ("steering", "speed", "accel"))
    np.testing.assert_allclose(
        steering.column("steering_rad"), tr.steering_rad(t_s(steering.t_ns)), atol=1e-6
    )
    np.testing.assert_allclose(speed.column("speed_mps"), tr.speed_mps(t_s(speed.t_ns)), atol=1e-5)
    np.testing.assert_allclose(accel.column("accel_mps2"), tr.accel_mps2(t_s(accel.t_ns)), atol=1e-5)
    assert signals.notes["accel_source"] == "/vehicle/brake_info_report accel_over_ground"
    imu, gnss = signals.streams["imu"], signals.streams["gnss"]
    assert imu.columns == IMU_COLUMNS + IMU_ORIENTATION_COLUMNS and gnss.columns == GNSS_COLUMNS
    np.testing.assert_allclose(imu.column("wz_radps"), tr.yaw_rate_radps(t_s(imu.t_ns)), atol=1e-9)
    assert len(gnss) == 3 and signals.notes["gnss_topic"] == "/vehicle/gps/fix"
    assert signals.counts == {}


def test_fix_is_preferred_over_vehicle_gps_and_imu_data_is_the_fallback(tmp_path: Path) -> None:
    spec = bf.BagSpec(duration_s=1.5, gnss_topics=("/vehicle/gps/fix", "/fix"), imu_topics=("/imu/data",))
    signals = only_drive(UdacitySource([bf.write_drive(tmp_path, spec).paths[0]])).read_signals()
    assert signals.notes["gnss_topic"] == "/fix" and signals.notes["imu_topic"] == "/imu/data"


def test_without_brake_info_accel_is_the_smoothed_derivative_of_twist_speed(tmp_path: Path) -> None:
    spec = bf.BagSpec(duration_s=4.0, brake_info=False, twist=True, extras=False)
    signals = only_drive(UdacitySource(bf.write_drive(tmp_path, spec).paths)).read_signals()
    assert signals.notes["speed_topic"] == "/vehicle/twist"
    assert signals.notes["accel_source"].startswith("derivative of /vehicle/twist twist.linear.x")
    accel = signals.streams["accel"]
    inner = (t_s(accel.t_ns) > 0.4) & (t_s(accel.t_ns) < 3.6)
    truth = bf.TRAJECTORY.accel_mps2(t_s(accel.t_ns))
    np.testing.assert_allclose(accel.column("accel_mps2")[inner], truth[inner], atol=0.05)


def test_2016_bags_without_twist_take_speed_from_the_steering_report(tmp_path: Path) -> None:
    spec = bf.BagSpec(duration_s=1.0, brake_info=False, extras=False)
    signals = only_drive(UdacitySource(bf.write_drive(tmp_path, spec).paths)).read_signals()
    assert signals.notes["speed_topic"] == "/vehicle/steering_report"
    assert signals.notes["accel_source"].startswith("derivative of /vehicle/steering_report speed")


@pytest.mark.parametrize(
    ("stem", "camera", "topic"),
    [
        ("2016-10-25-11-24-52", "center", "/left_camera/image_color/compressed"),
        ("2016-10-25-11-24-52", "left", "/center_camera/image_color/compressed"),
        ("2016-10-25-11-24-52", "right", "/right_camera/image_color/compressed"),
        ("2016-11-18-10-00-00", "center", "/center_camera/image_color/compressed"),
        ("2016-11-18-10-00-00", "left", "/left_camera/image_color/compressed"),
    ],
)
def test_left_and_center_cameras_are_swapped_in_2016_10_25_bags(
    tmp_path: Path, stem: str, camera: str, topic: str
) -> None:
    spec = bf.BagSpec(duration_s=0.3, cameras=("center", "left", "right"), extras=False)
    written = bf.write_drive(tmp_path, spec, stem=stem)
    signals = only_drive(UdacitySource(written.paths, camera=camera)).read_signals()
    assert signals.notes["camera_topic"] == topic
    assert ("camera_swap" in signals.notes) == (topic.split("_")[0].lstrip("/") != camera)


def test_bags_split_by_sensor_and_by_time_merge_into_one_drive(tmp_path: Path) -> None:
    for split in ("sensor", "time"):
        written = bf.write_drive(tmp_path / split, bf.BagSpec(duration_s=2.0, split=split, extras=False))
        drive = only_drive(UdacitySource([tmp_path / split]))
        signals = drive.read_signals()
        assert len(drive.source_files()) == 2
        np.testing.assert_array_equal(signals.camera_t_ns, written.camera_t_ns["center"])
        assert len(list(drive.iter_frames())) == len(signals.camera_t_ns) == 40


def test_separate_folders_and_pauses_become_separate_sorted_drives(tmp_path: Path) -> None:
    spec = bf.BagSpec(duration_s=0.5, extras=False)
    bf.write_drive(tmp_path / "b_run", spec, stem="x")
    bf.write_drive(tmp_path / "a_run", spec, stem="x")
    bf.write_drive(
        tmp_path / "a_run",
        bf.BagSpec(duration_s=0.5, extras=False, start_ns=bf.START_NS + 60 * 10**9),
        stem="y",
    )
    drives = UdacitySource([tmp_path]).drives()
    first, copy, y = (d.drive_id for d in drives)  # ids from the bags' own names, never the folders'
    assert first.startswith("x-") and copy == f"{first}-copy" and y == "y"  # x twice: the same bytes


def test_a_gnss_gap_longer_than_the_tolerance_is_counted_not_filled(tmp_path: Path) -> None:
    spec = bf.BagSpec(duration_s=6.0, gnss_gap_s=(1.5, 4.5), extras=False)
    signals = only_drive(UdacitySource(bf.write_drive(tmp_path, spec).paths)).read_signals()
    gnss = signals.streams["gnss"]
    assert signals.counts["gnss_gap"] == 1 and float(signals.notes["gnss_longest_gap_s"]) > 2.5
    assert not np.any((t_s(gnss.t_ns) > 1.5) & (t_s(gnss.t_ns) < 4.5))
    assert np.all(gnss.column("lat_deg") != 0.0)


def test_camera_only_bags_are_an_error_naming_the_missing_vehicle_topics(tmp_path: Path) -> None:
    written = bf.write_drive(tmp_path, bf.BagSpec(duration_s=0.5, split="sensor"))
    with pytest.raises(
        SourceError, match=r"no imu topic \(/vehicle/imu/data_raw or /imu/data\).*Add the bags"
    ):
        only_drive(UdacitySource([written.paths[0]])).read_signals()


def test_describe_records_camera_map_and_digests_and_rebuilds(tmp_path: Path) -> None:
    bf.write_drive(tmp_path, bf.BagSpec(duration_s=0.5, extras=False, cameras=("center", "right")))
    source = UdacitySource([tmp_path], camera="right")
    described = source.describe()
    assert described["camera"] == "right" and described["topic_map"]["camera"]["choice"] == "right"
    assert described["topic_map"]["options"]["steering_ratio"] == 14.8
    rebuilt = get_source("udacity", described, {sha256_file(p): p for p in tmp_path.rglob("*.bag")})
    assert rebuilt.describe() == described
    assert rebuilt.drives()[0].read_signals().notes["camera_topic"] == "/right_camera/image_color/compressed"


def test_a_udacity_dataset_rebuilds_to_the_same_version_id(tmp_path: Path) -> None:
    from karnet_data.build.pipeline import build_dataset
    from karnet_data.build.rebuild import rebuild
    from karnet_data.stages.recipe import IngestConfig

    bf.write_drive(tmp_path / "bags" / "run", bf.BagSpec(duration_s=2.5, extras=False))
    built = build_dataset(UdacitySource([tmp_path / "bags"]), IngestConfig(), tmp_path / "ds")
    again = rebuild(tmp_path / "ds")
    assert again.rebuilt_version_id == again.recorded_version_id == built.version_id
