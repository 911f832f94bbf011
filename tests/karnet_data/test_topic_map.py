"""`karnet_data.sources.rosbag.topic_map`: every value type-checked, and what an ingest needs refused early."""

from __future__ import annotations

import copy
import re
from pathlib import Path
from typing import Any

import pytest

from karnet_data.errors import ConfigError
from karnet_data.sources.rosbag.topic_map import MANDATORY, load_topic_map, parse_topic_map

COMPLETE: dict[str, Any] = {
    "name": "car",
    "camera": {"topics": ["/cam"]},
    "imu": {"topics": ["/imu"]},
    "gnss": {"topics": ["/fix"]},
    "steering": {"topics": [{"topic": "/steer", "fields": {"steering_rad": "angle"}}]},
    "speed": {"topics": [{"topic": "/twist", "fields": {"speed_mps": "twist.linear.x"}}]},
}


def complete(**changes: Any) -> dict[str, Any]:
    """The complete map with tables replaced (None: left out)."""
    data = copy.deepcopy(COMPLETE)
    for key, value in changes.items():
        if value is None:
            data.pop(key)
        else:
            data[key] = value
    return data


def test_a_complete_map_reads_with_every_needed_stream_required_and_accel_optional() -> None:
    topic_map = parse_topic_map(complete(accel={"topics": ["/a"]}))
    assert all(topic_map.streams[n].required for n in ("imu", "gnss", "steering", "speed"))
    assert not topic_map.streams["accel"].required and topic_map.camera.required


# --- defect 7: values are type-checked, not coerced --------------------------------------------


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        (
            {"accel": {"topics": ["/a"], "required": "false"}},
            r"accel\.required must be true or false.*'false' \(a string\)",
        ),
        ({"imu": {"topics": "/imu"}}, r"imu\.topics must be a list of topic names.*'/imu' \(a string\)"),
        ({"camera": {"topics": "/cam"}}, r"camera\.topics must be a list of strings.*'/cam' \(a string\)"),
        (
            {"camera": {"topics": ["/cam"], "required": 1}},
            r"camera\.required must be true or false.*1 \(a number\)",
        ),
        ({"name": 7}, r"name must be a string, got 7 \(a number\)"),
        ({"options": {"steering_ratio": "14.8"}}, r"options\.steering_ratio must be a number, got '14\.8'"),
        ({"options": {"accel_from_speed": "yes"}}, r"options\.accel_from_speed must be true or false"),
        ({"options": {"imu_axes": "xyz"}}, r"options\.imu_axes must be a list of strings"),
        ({"options": []}, r"options must be a table, got \[\] \(a list\)"),
        ({"gnss": ["/fix"]}, r"gnss must be a table"),
        ({"imu": {"topics": ["/imu"], "clock": 3}}, r"imu\.clock must be a string, got 3"),
        (
            {"steering": {"topics": [{"topic": "/s", "fields": {"steering_rad": 1}}]}},
            r"steering\.topics\.fields\.steering_rad must be a string, got 1",
        ),
        ({"steering": {"topics": [{"topic": ["/s"]}]}}, r"steering\.topics\.topic must be a string"),
        (
            {"imu": {"topics": ["/imu"], "rate": 100}},
            r"unknown key\(s\) imu\.rate; the keys of \[imu\] are: clock, required, topics",
        ),
    ],
)
def test_a_value_of_the_wrong_type_is_one_error_naming_key_type_and_value(
    changes: dict[str, Any], match: str
) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_topic_map(complete(**changes), where="topic map car.toml")


def test_the_error_names_the_file_it_came_from(tmp_path: Path) -> None:
    path = tmp_path / "car.toml"
    path.write_text('[camera]\ntopics = ["/cam"]\nrequired = "false"\n')
    with pytest.raises(ConfigError, match=r"^topic map .*car\.toml: camera\.required must be true or false"):
        load_topic_map(path)


def test_a_swap_without_glob_is_an_error_not_a_key_error() -> None:
    camera = {"choices": {"a": ["/a"], "b": ["/b"]}, "swaps": [{"choices": ["a", "b"]}]}
    with pytest.raises(ConfigError, match=r"camera\.swaps needs glob"):
        parse_topic_map(complete(camera=camera))


# --- defect 6: what an ingest needs cannot be left out or made optional ------------------------


@pytest.mark.parametrize("stream", ["imu", "gnss", "steering", "speed"])
def test_leaving_out_a_needed_stream_is_refused_naming_it_and_why(stream: str) -> None:
    with pytest.raises(
        ConfigError, match=rf"a \[{stream}\] table is required: {re.escape(MANDATORY[stream])}"
    ):
        parse_topic_map(complete(**{stream: None}))


@pytest.mark.parametrize("stream", ["camera", "imu", "gnss", "steering", "speed"])
def test_required_false_on_a_needed_stream_is_refused_naming_the_key(stream: str) -> None:
    data = complete()
    data[stream] = {**data[stream], "required": False}
    with pytest.raises(
        ConfigError, match=rf"{stream}\.required = false is not allowed: {re.escape(MANDATORY[stream])}"
    ):
        parse_topic_map(data)


def test_accel_may_be_left_out_only_while_it_can_be_derived_from_speed() -> None:
    assert "accel" not in parse_topic_map(complete()).streams
    with pytest.raises(ConfigError, match=r"options\.accel_from_speed = false needs an \[accel\] table"):
        parse_topic_map(complete(options={"accel_from_speed": False}))
    optional = {"topics": ["/a"], "required": False}
    with pytest.raises(ConfigError, match=r"accel_from_speed = false needs .*required = true"):
        parse_topic_map(complete(options={"accel_from_speed": False}, accel=optional))
    required = parse_topic_map(
        complete(options={"accel_from_speed": False}, accel={"topics": ["/a"], "required": True})
    )
    assert required.streams["accel"].required


def test_a_partial_map_may_leave_streams_out_for_reading_a_few() -> None:
    topic_map = parse_topic_map(
        {"camera": {"topics": ["/cam"], "required": False}, "imu": {"topics": ["/i"]}}, partial=True
    )
    assert set(topic_map.streams) == {"imu"} and not topic_map.camera.required
