"""Bags and topic maps that cannot be one drive's, refused in one line before any message is read:
recordings of the same time in one folder (never merged, locally or on Ray), a map field that names no
number, a boolean given as a string; and inputs that are no bag at all (a FIFO, a device), or frames
without bytes, which never become a traceback."""

from __future__ import annotations

import dataclasses
import os
import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_data.build.pipeline import build_dataset
from karnet_data.build.ray_runner import RayCluster
from karnet_data.errors import ConfigError, SourceError
from karnet_data.sources.rosbag.bag_files import find_bag_paths
from karnet_data.sources.rosbag.camera import decode_compressed
from karnet_data.sources.rosbag.source import RosbagSource
from karnet_data.sources.rosbag.topic_map import load_topic_map, parse_topic_map
from karnet_data.sources.rosbag.udacity import UdacitySource, udacity_topic_map
from karnet_data.stages.recipe import IngestConfig
from tests.karnet_data import bag_factory as bf

runner = CliRunner()
UDACITY_TOML = Path(__file__).resolve().parents[2] / "karnet_data" / "topic_maps" / "udacity.toml"


def cli(*args: object) -> tuple[int, list[str]]:
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return result.exit_code, result.stderr.strip().splitlines()


def two_drives(folder: Path, offset_s: float) -> list[Path]:
    """Two different drives (other seeds, other names) in one folder, the second `offset_s` later."""
    first = bf.write_drive(folder, bf.BagSpec(duration_s=2.0, extras=False, seed=1), stem="drive_a").paths
    start = bf.START_NS + round(offset_s * 1e9)
    spec = bf.BagSpec(duration_s=2.0, extras=False, seed=2, start_ns=start)
    return first + bf.write_drive(folder, spec, stem="drive_b").paths


@pytest.mark.parametrize("offset_s", [0.0, 0.7, 1.4])
def test_bags_of_one_time_in_one_folder_are_refused_naming_both(tmp_path: Path, offset_s: float) -> None:
    a, b = two_drives(tmp_path / "bags", offset_s)
    pattern = rf"bags {a} and {b} both hold /center_camera/image_color/compressed over the same"
    with pytest.raises(SourceError, match=pattern):
        UdacitySource([tmp_path / "bags"]).drives()
    for extra in ([], ["--ray"]):  # refused before any drive runs, with Ray as without
        code, err = cli("ingest", "udacity", tmp_path / "bags", "--out", tmp_path / "ds", *extra)
        assert code == 1 and len(err) == 1 and "two recordings of one time, not parts of one drive" in err[0]
        assert not (tmp_path / "ds").exists()
    with pytest.raises(SourceError, match=pattern):
        build_dataset(UdacitySource([tmp_path / "bags"]), IngestConfig(), tmp_path / "ds", ray=RayCluster())


def test_bags_that_follow_each_other_still_form_one_drive(tmp_path: Path) -> None:
    two_drives(tmp_path / "bags", 2.05)  # starts as the first ends: a recording split by size
    (drive,) = UdacitySource([tmp_path / "bags"]).drives()
    assert drive.drive_id == "drive_a"


def test_bags_of_one_time_in_separate_folders_are_separate_drives(tmp_path: Path) -> None:
    bf.write_drive(tmp_path / "a", bf.BagSpec(duration_s=1.0, extras=False, seed=1), stem="drive_a")
    bf.write_drive(tmp_path / "b", bf.BagSpec(duration_s=1.0, extras=False, seed=2), stem="drive_b")
    assert [d.drive_id for d in UdacitySource([tmp_path]).drives()] == ["drive_a", "drive_b"]


BOOLEAN_KEYS = [("camera", "required"), ("imu", "required"), ("gnss", "required"), ("steering", "required"),
                ("speed", "required"), ("accel", "required"), ("options", "accel_from_speed")]  # fmt: skip


@pytest.mark.parametrize(("table", "key"), BOOLEAN_KEYS)
@pytest.mark.parametrize("value", ["false", "true", 0, 1])
def test_every_boolean_of_a_topic_map_refuses_another_type(table: str, key: str, value: object) -> None:
    data = tomllib.loads(UDACITY_TOML.read_text())
    data[table][key] = value
    with pytest.raises(
        ConfigError, match=rf"m\.toml: {table}\.{key} must be true or false \(a boolean, unquoted\)"
    ):
        parse_topic_map(data, "m.toml")


@pytest.mark.parametrize(("field", "kind"), [("enabled", "bool"), ("header.frame_id", "string")])
def test_a_map_field_that_names_no_number_is_refused_naming_the_key(
    tmp_path: Path, field: str, kind: str
) -> None:
    bag = bf.write_drive(tmp_path / "bags", bf.BagSpec(duration_s=1.0, extras=False)).paths[0]
    topic_map = udacity_topic_map()
    steering = topic_map.streams["steering"]
    spec = dataclasses.replace(steering.topics[0], fields={"steering_rad": field})
    streams = {**topic_map.streams, "steering": dataclasses.replace(steering, topics=(spec,))}
    with pytest.raises(
        SourceError,
        match=rf"topic map 'udacity': steering\.topics\.fields\.steering_rad = '{field}' is a {kind} field of "
        rf"dbw_mkz_msgs/msg/SteeringReport \(bag {bag}",
    ):
        RosbagSource([bag], dataclasses.replace(topic_map, streams=streams)).drives()


def test_a_fifo_or_a_device_given_as_a_bag_is_one_line(tmp_path: Path) -> None:
    fifo = tmp_path / "drive.bag"
    os.mkfifo(fifo)
    for path in (fifo, Path("/dev/null")):
        with pytest.raises(SourceError, match=r"is neither a file nor a folder \(a device, FIFO or socket\)"):
            find_bag_paths([path])
        code, err = cli("ingest", "udacity", path, "--out", tmp_path / "ds")
        assert (
            code == 1 and len(err) == 1 and err[0].startswith(f"error: {path} is neither a file nor a folder")
        )
    bags = tmp_path / "bags"
    bf.write_drive(bags, bf.BagSpec(duration_s=0.5, extras=False))
    os.mkfifo(bags / "stuck.bag")  # among real bags: skipped, never opened (its read would block)
    assert [p.name for p in find_bag_paths([bags])] == ["2016-11-18-10-00-00.bag"]
    topics = tmp_path / "map.toml"
    os.mkfifo(topics)
    with pytest.raises(ConfigError, match="is not a regular file"):
        load_topic_map(topics)


def test_frames_without_bytes_are_corrupt_frames_not_a_traceback(tmp_path: Path) -> None:
    import numpy as np

    assert decode_compressed(np.zeros(0, np.uint8)) is None
    bag = bf.write_drive(
        tmp_path / "some", bf.BagSpec(duration_s=3.0, extras=False, empty_frames=(3, 4))
    ).paths[0]
    code, err = cli("ingest", "udacity", bag, "--out", tmp_path / "ds")
    assert code == 0, err
    every = tuple(range(100))
    bag = bf.write_drive(
        tmp_path / "all", bf.BagSpec(duration_s=3.0, extras=False, empty_frames=every)
    ).paths[0]
    code, err = cli("ingest", "udacity", bag, "--out", tmp_path / "ds2")
    assert code == 1 and [line for line in err if line.startswith("error:")] == err[-1:]  # beside the bar
    assert "no frame survived alignment" in err[-1] and "corrupt_image" in err[-1]
