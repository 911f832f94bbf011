"""The topic map: which bag topics and message fields fill each canonical stream of a drive.

A topic map (TOML, parsed with tomllib) names, per canonical stream, the topics in preference order
and the message field paths that fill that stream's columns, plus the camera topics (plain or per
named choice, with per-bag swaps) and a few options (steering ratio, IMU axes, tolerances). This
module holds the frozen dataclasses of a map, the default field paths of well-known message types,
and the parsing and validation of the TOML (values read by type in `toml_values`), whose errors
name the file, the key, the expected type and the value; it reads no bags.

What an ingest needs decides what a map may leave out (`MANDATORY`): the camera (the frames' clock),
IMU and GNSS (the EKF), steering (the action class) and speed (a column of every frame) are required,
and `required = false` on them is refused when the map is read. Only [accel] is optional: without its
topic the acceleration is derived from speed (`options.accel_from_speed`).
"""

from __future__ import annotations

import enum
import fnmatch
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from karnet_data.config import to_dict
from karnet_data.errors import ConfigError
from karnet_data.records import (
    ACCEL_COLUMNS,
    GNSS_COLUMNS,
    IMU_COLUMNS,
    IMU_ORIENTATION_COLUMNS,
    SPEED_COLUMNS,
    STEERING_COLUMNS,
)
from karnet_data.sources.rosbag.toml_values import (
    boolean,
    no_unknown,
    number,
    str_list,
    string,
    table,
    type_error,
)

STREAM_COLUMNS: dict[str, tuple[str, ...]] = {
    "imu": IMU_COLUMNS + IMU_ORIENTATION_COLUMNS,
    "gnss": GNSS_COLUMNS,
    "steering": STEERING_COLUMNS,
    "accel": ACCEL_COLUMNS,
    "speed": SPEED_COLUMNS,
}
STREAM_NAMES = tuple(STREAM_COLUMNS)
# Columns a sample must have finite; IMU orientation may be unknown (NaN) and the sample kept.
REQUIRED_COLUMNS: dict[str, tuple[str, ...]] = {**STREAM_COLUMNS, "imu": IMU_COLUMNS}

# Why an ingest cannot do without each of these; quoted by the errors that refuse leaving one out.
MANDATORY: dict[str, str] = {
    "camera": "the camera stamps are the clock of the frames",
    "imu": "the EKF predicts with the IMU",
    "gnss": "the EKF corrects with the GNSS fixes",
    "steering": "the action class of every frame is made from steering and acceleration",
    "speed": "speed_mps is a column of every frame, and accel is derived from it without [accel]",
}

IMU_TYPE = "sensor_msgs/msg/Imu"
NAVSATFIX_TYPE = "sensor_msgs/msg/NavSatFix"

# Field paths used when a topic of a well-known type names no `fields`.
DEFAULT_FIELDS: dict[tuple[str, str], dict[str, str]] = {
    ("imu", IMU_TYPE): {
        "ax_mps2": "linear_acceleration.x",
        "ay_mps2": "linear_acceleration.y",
        "az_mps2": "linear_acceleration.z",
        "wx_radps": "angular_velocity.x",
        "wy_radps": "angular_velocity.y",
        "wz_radps": "angular_velocity.z",
        "qx": "orientation.x",
        "qy": "orientation.y",
        "qz": "orientation.z",
        "qw": "orientation.w",
    },
    ("gnss", NAVSATFIX_TYPE): {"lat_deg": "latitude", "lon_deg": "longitude", "alt_m": "altitude"},
    ("speed", "geometry_msgs/msg/TwistStamped"): {"speed_mps": "twist.linear.x"},
    ("speed", "nav_msgs/msg/Odometry"): {"speed_mps": "twist.twist.linear.x"},
}
_AXES = ("x", "y", "z", "-x", "-y", "-z")


class Clock(enum.StrEnum):
    """Which stamp a stream prefers: the header (receive time only when all headers are zero)."""

    HEADER = "header"
    RECEIVE = "receive"


@dataclass(frozen=True, kw_only=True)
class TopicSpec:
    """One candidate topic of a stream and the field path of each column (empty: type defaults)."""

    topic: str
    fields: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class StreamSpec:
    topics: tuple[TopicSpec, ...]
    required: bool = (
        True  # a drive without any of its topics is an error (read from TOML: accel only may be false)
    )
    clock: Clock = Clock.HEADER


@dataclass(frozen=True, kw_only=True)
class CameraSwap:
    """Bags whose file or folder name matches `glob` have the topics of two choices swapped."""

    glob: str
    choices: tuple[str, str]


@dataclass(frozen=True, kw_only=True)
class CameraSpec:
    """Camera topics in preference order, either plain or per named choice (`--camera left`)."""

    topics: tuple[str, ...] = ()
    choices: dict[str, tuple[str, ...]] = field(default_factory=dict)
    choice: str = ""
    swaps: tuple[CameraSwap, ...] = ()
    required: bool = True
    clock: Clock = Clock.HEADER

    def candidates(self, names: Sequence[str]) -> tuple[tuple[str, ...], str | None]:
        """Topics to try for bags named `names` (file stem, folder), and the swap applied if any."""
        if not self.choices:
            return self.topics, None
        choice = self.choice
        for swap in self.swaps:
            if choice in swap.choices and any(fnmatch.fnmatch(n, swap.glob) for n in names):
                a, b = swap.choices
                swapped = b if choice == a else a
                return self.choices[swapped], f"{swap.glob}: {choice} read from {swapped} topics"
        return self.choices[choice], None


@dataclass(frozen=True, kw_only=True)
class MapOptions:
    steering_ratio: float = 1.0  # steering-wheel angle / road-wheel angle (1 if already road-wheel)
    steering_sign: float = 1.0  # -1 when the bag's positive steering is to the right
    imu_axes: tuple[str, str, str] = ("x", "y", "z")  # bag axis giving our x, y, z (REP-103 FLU)
    gnss_max_gap_s: float = 2.5  # GNSS intervals longer than this are counted as gaps
    max_stamp_offset_s: float = 2.0  # header stamps this far from the median header-receive offset
    accel_from_speed: bool = True  # derive accel from speed when no accel topic is present
    accel_window_s: float = 0.5  # window of the local linear fit of that derivative


@dataclass(frozen=True, kw_only=True)
class TopicMap:
    name: str
    description: str = ""
    camera: CameraSpec
    streams: dict[str, StreamSpec]
    options: MapOptions = MapOptions()

    def with_camera(self, choice: str) -> TopicMap:
        if not self.camera.choices:
            raise ConfigError(f"topic map {self.name!r} has no camera choices; --camera does not apply")
        if choice not in self.camera.choices:
            known = ", ".join(sorted(self.camera.choices))
            raise ConfigError(f"camera {choice!r} is not in topic map {self.name!r}; use one of: {known}")
        return replace(self, camera=replace(self.camera, choice=choice))


def load_topic_map(path: Path) -> TopicMap:
    """Read a topic map TOML file; errors name the file and the bad key."""
    if path.exists() and not path.is_file() and not path.is_dir():  # a FIFO's read would block
        raise ConfigError(f"topic map {path} is not a regular file; pass the .toml file to --topics")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(
            f"topic map {path} does not exist; `karnet inspect BAG --topic-map` prints a starter"
        ) from None
    except IsADirectoryError:
        raise ConfigError(f"topic map {path} is a folder; pass the .toml file to --topics") from None
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"topic map {path} is not UTF-8 text (byte {err.start}); save it as UTF-8 TOML"
        ) from None
    except OSError as err:
        raise ConfigError(f"topic map {path} cannot be read ({err.strerror})") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"topic map {path} is not valid TOML: {err}") from None
    return parse_topic_map(data, where=f"topic map {path}")


def parse_topic_map(data: dict[str, Any], where: str = "topic map", *, partial: bool = False) -> TopicMap:
    """A topic map from TOML tables (or from `topic_map_to_dict` output), every value type-checked.

    A map is complete unless `partial`: it has every stream an ingest needs (`MANDATORY`), none of
    them marked `required = false`, and an acceleration (an [accel] table or `accel_from_speed`).
    A partial map (tests, tools reading a few streams) may leave streams out or make them optional.
    """
    no_unknown(data, {"name", "description", "camera", "options", *STREAM_NAMES}, where, "")
    if "camera" not in data:
        raise ConfigError(f"{where}: a [camera] table is required (the camera is the clock of the frames)")
    topic_map = TopicMap(
        name=string(data, "name", where, "custom"),
        description=string(data, "description", where, ""),
        camera=_parse_camera(table(data, "camera", where), where),
        streams={n: _parse_stream(n, table(data, n, where), where) for n in STREAM_NAMES if n in data},
        options=_parse_options(table(data, "options", where), where),
    )
    if not partial:
        _check_complete(topic_map, where)
    return topic_map


def _check_complete(topic_map: TopicMap, where: str) -> None:
    """Refuse, naming the key, a map that leaves out or makes optional a stream an ingest needs."""
    if not topic_map.camera.required:
        raise ConfigError(f"{where}: camera.required = false is not allowed: {MANDATORY['camera']}")
    for name in STREAM_NAMES:
        if name not in MANDATORY:
            continue
        if name not in topic_map.streams:
            raise ConfigError(f"{where}: a [{name}] table is required: {MANDATORY[name]}; add its topics")
        if not topic_map.streams[name].required:
            raise ConfigError(f"{where}: {name}.required = false is not allowed: {MANDATORY[name]}")
    if not topic_map.options.accel_from_speed:
        accel = topic_map.streams.get("accel")
        if accel is None or not accel.required:
            raise ConfigError(
                f"{where}: options.accel_from_speed = false needs an [accel] table with required = true "
                "(the action class needs an acceleration on every frame)"
            )


def topic_map_to_dict(topic_map: TopicMap) -> dict[str, Any]:
    """JSON values that `parse_topic_map` turns back into the same map (recorded by `describe`)."""
    out: dict[str, Any] = to_dict(topic_map)
    streams = out.pop("streams")
    out.update(streams)
    return out


def _parse_clock(data: dict[str, Any], where: str, prefix: str) -> Clock:
    value = string(data, "clock", where, Clock.HEADER.value, prefix)
    try:
        return Clock(value)
    except ValueError:
        raise ConfigError(f"{where}: {prefix}.clock {value!r} must be 'header' or 'receive'") from None


# --- the tables -----------------------------------------------------------------------------------


def _parse_stream(name: str, data: dict[str, Any], where: str) -> StreamSpec:
    no_unknown(data, {"topics", "required", "clock"}, where, name)
    items = data.get("topics", [])
    if not isinstance(items, list | tuple):
        raise type_error(where, f"{name}.topics", "a list of topic names or of {topic, fields} tables", items)
    topics = tuple(_parse_topic(name, item, where) for item in items)
    if not topics:
        raise ConfigError(f"{where}: {name}.topics: list at least one topic, e.g. topics = ['/imu/data']")
    return StreamSpec(
        topics=topics,
        required=boolean(data, "required", where, name != "accel", name),
        clock=_parse_clock(data, where, name),
    )


def _parse_topic(name: str, item: Any, where: str) -> TopicSpec:
    key = f"{name}.topics"
    if isinstance(item, str):
        return TopicSpec(topic=item)
    if not isinstance(item, dict):
        raise type_error(where, key, "a list of topic names or of {topic, fields} tables", item)
    no_unknown(item, {"topic", "fields"}, where, key)
    if "topic" not in item:
        raise ConfigError(f"{where}: every entry of {key} needs topic = '/name', got {item!r}")
    fields = table(item, "fields", where, key)
    no_unknown(fields, set(STREAM_COLUMNS[name]), where, f"{key}.fields")
    return TopicSpec(
        topic=string(item, "topic", where, "", key),
        fields={k: string(fields, k, where, "", f"{key}.fields") for k in fields},
    )


def _parse_camera(data: dict[str, Any], where: str) -> CameraSpec:
    no_unknown(data, {"topics", "choices", "choice", "swaps", "required", "clock"}, where, "camera")
    choices_table = table(data, "choices", where, "camera")
    choices = {k: str_list(v, where, f"camera.choices.{k}") for k, v in choices_table.items()}
    topics = str_list(data.get("topics", []), where, "camera.topics")
    if not choices and not topics:
        raise ConfigError(f"{where}: [camera] needs topics = [...] or a [camera.choices] table")
    choice = string(data, "choice", where, next(iter(sorted(choices)), ""), "camera")
    if choices and choice not in choices:
        raise ConfigError(f"{where}: camera.choice {choice!r} is not one of {sorted(choices)}")
    swaps = data.get("swaps", [])
    if not isinstance(swaps, list | tuple):
        raise type_error(where, "camera.swaps", "a list of {glob, choices} tables", swaps)
    return CameraSpec(
        topics=topics,
        choices=choices,
        choice=choice,
        swaps=tuple(_parse_swap(item, sorted(choices), where) for item in swaps),
        required=boolean(data, "required", where, True, "camera"),
        clock=_parse_clock(data, where, "camera"),
    )


def _parse_swap(item: Any, choices: list[str], where: str) -> CameraSwap:
    key = "camera.swaps"
    if not isinstance(item, dict):
        raise type_error(where, key, "a list of {glob, choices} tables", item)
    no_unknown(item, {"glob", "choices"}, where, key)
    missing = [k for k in ("glob", "choices") if k not in item]
    if missing:
        raise ConfigError(f"{where}: every entry of {key} needs glob = '...' and choices = [A, B]")
    pair = str_list(item["choices"], where, f"{key}.choices")
    if len(pair) != 2 or not set(pair) <= set(choices):
        raise ConfigError(f"{where}: {key}.choices names two of {choices}, got {list(pair)}")
    return CameraSwap(glob=string(item, "glob", where, "", key), choices=(pair[0], pair[1]))


def _parse_options(data: dict[str, Any], where: str) -> MapOptions:
    defaults = MapOptions()
    no_unknown(data, set(to_dict(defaults)), where, "options")
    axes = str_list(data.get("imu_axes", defaults.imu_axes), where, "options.imu_axes")
    if len(axes) != 3 or not set(axes) <= set(_AXES) or len({a[-1] for a in axes}) != 3:
        raise ConfigError(f"{where}: options.imu_axes {list(axes)} must permute x, y, z with optional '-'")
    numbers = {
        k: number(data, k, where, getattr(defaults, k), "options")
        for k in data
        if k not in ("imu_axes", "accel_from_speed")
    }
    for key, value in numbers.items():
        if not math.isfinite(value) or (key != "steering_sign" and value <= 0):
            raise ConfigError(f"{where}: options.{key} = {value} must be a positive number")
    if numbers.get("steering_sign", 1.0) not in (1.0, -1.0):
        raise ConfigError(f"{where}: options.steering_sign must be 1 or -1")
    return replace(
        defaults,
        **numbers,
        imu_axes=(axes[0], axes[1], axes[2]),
        accel_from_speed=boolean(data, "accel_from_speed", where, defaults.accel_from_speed, "options"),
    )
