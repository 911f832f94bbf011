"""The topic map: which bag topics and message fields fill each canonical stream of a drive.

A topic map (TOML, parsed with tomllib) names, per canonical stream, the topics in preference order
and the message field paths that fill that stream's columns, plus the camera topics (plain or per
named choice, with per-bag swaps) and a few options (steering ratio, IMU axes, tolerances). This
module holds the frozen dataclasses of a map, the default field paths of well-known message types,
and the parsing and validation of the TOML, whose errors name the file and the bad key; it reads no
bags.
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
    required: bool = False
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
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(
            f"topic map {path} does not exist; `karnet inspect BAG --topic-map` prints a starter"
        ) from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"topic map {path} is not valid TOML: {err}") from None
    return parse_topic_map(data, where=str(path))


def parse_topic_map(data: dict[str, Any], where: str = "topic map") -> TopicMap:
    """A topic map from TOML tables (or from `topic_map_to_dict` output)."""
    known = {"name", "description", "camera", "options", *STREAM_NAMES}
    _no_unknown(data, known, where)
    if "camera" not in data:
        raise ConfigError(f"{where}: a [camera] table is required")
    streams = {n: _parse_stream(n, data[n], f"{where}: [{n}]") for n in STREAM_NAMES if n in data}
    return TopicMap(
        name=str(data.get("name", "custom")),
        description=str(data.get("description", "")),
        camera=_parse_camera(data["camera"], f"{where}: [camera]"),
        streams=streams,
        options=_parse_options(data.get("options", {}), f"{where}: [options]"),
    )


def topic_map_to_dict(topic_map: TopicMap) -> dict[str, Any]:
    """JSON values that `parse_topic_map` turns back into the same map (recorded by `describe`)."""
    out: dict[str, Any] = to_dict(topic_map)
    streams = out.pop("streams")
    out.update(streams)
    return out


def _no_unknown(data: Any, known: set[str], where: str) -> None:
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table, got {data!r}")
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")


def _parse_clock(value: Any, where: str) -> Clock:
    try:
        return Clock(value)
    except ValueError:
        raise ConfigError(f"{where}: clock {value!r} must be 'header' or 'receive'") from None


def _str_tuple(value: Any, where: str) -> tuple[str, ...]:
    if isinstance(value, str) or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{where}: expected a list of topic names, got {value!r}")
    return tuple(value)


def _parse_stream(name: str, data: Any, where: str) -> StreamSpec:
    _no_unknown(data, {"topics", "required", "clock"}, where)
    topics = []
    for item in data.get("topics", []):
        if isinstance(item, str):
            item = {"topic": item}
        _no_unknown(item, {"topic", "fields"}, f"{where} topic")
        if "topic" not in item:
            raise ConfigError(f"{where}: every entry of topics needs topic = '/name', got {item!r}")
        fields = item.get("fields", {})
        _no_unknown(fields, set(STREAM_COLUMNS[name]), f"{where} fields")
        topics.append(TopicSpec(topic=str(item["topic"]), fields={str(k): str(v) for k, v in fields.items()}))
    if not topics:
        raise ConfigError(f"{where}: list at least one topic, e.g. topics = ['/imu/data']")
    return StreamSpec(
        topics=tuple(topics),
        required=bool(data.get("required", False)),
        clock=_parse_clock(data.get("clock", "header"), where),
    )


def _parse_camera(data: Any, where: str) -> CameraSpec:
    _no_unknown(data, {"topics", "choices", "choice", "swaps", "required", "clock"}, where)
    choices = {str(k): _str_tuple(v, f"{where} choices.{k}") for k, v in data.get("choices", {}).items()}
    topics = _str_tuple(data.get("topics", []), f"{where} topics")
    if not choices and not topics:
        raise ConfigError(f"{where}: give topics = [...] or a [camera.choices] table")
    choice = str(data.get("choice", next(iter(sorted(choices)), "")))
    if choices and choice not in choices:
        raise ConfigError(f"{where}: choice {choice!r} is not one of {sorted(choices)}")
    swaps = []
    for item in data.get("swaps", []):
        _no_unknown(item, {"glob", "choices"}, f"{where} swaps")
        pair = _str_tuple(item["choices"], f"{where} swaps.choices")
        if len(pair) != 2 or not set(pair) <= set(choices):
            raise ConfigError(f"{where}: a swap names two of {sorted(choices)}, got {list(pair)}")
        swaps.append(CameraSwap(glob=str(item["glob"]), choices=(pair[0], pair[1])))
    return CameraSpec(
        topics=topics,
        choices=choices,
        choice=choice,
        swaps=tuple(swaps),
        required=bool(data.get("required", True)),
        clock=_parse_clock(data.get("clock", "header"), where),
    )


def _parse_options(data: Any, where: str) -> MapOptions:
    defaults = MapOptions()
    _no_unknown(data, set(to_dict(defaults)), where)
    axes = tuple(str(a) for a in data.get("imu_axes", defaults.imu_axes))
    if len(axes) != 3 or not set(axes) <= set(_AXES) or len({a[-1] for a in axes}) != 3:
        raise ConfigError(f"{where}: imu_axes {list(axes)} must permute x, y, z with optional '-'")
    numbers = {
        k: _number(v, f"{where} {k}") for k, v in data.items() if k not in ("imu_axes", "accel_from_speed")
    }
    for key, value in numbers.items():
        if not math.isfinite(value) or (key != "steering_sign" and value <= 0):
            raise ConfigError(f"{where}: {key} = {value} must be a positive number")
    if numbers.get("steering_sign", 1.0) not in (1.0, -1.0):
        raise ConfigError(f"{where}: steering_sign must be 1 or -1")
    return replace(
        defaults,
        **numbers,
        imu_axes=(axes[0], axes[1], axes[2]),
        accel_from_speed=bool(data.get("accel_from_speed", defaults.accel_from_speed)),
    )


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    return float(value)
