"""A generic ROS bag source driven by a topic map: ROS1 `.bag`, ROS2 bag folders, `.mcap`, `.db3`.

A *topic map* (TOML, parsed with tomllib) names, per canonical stream, the topics in preference
order and the message field paths that fill that stream's columns, plus a few options (steering
ratio, IMU axes, tolerances). Another car's bags need a map, not code. The Udacity preset
(`karnet_data/topic_maps/udacity.toml`) is one such map.

Reading follows the facts in `reference/udacity.md`:
- stamps are `header.stamp` as int64 ns; the bag receive time is the recorded fallback for a
  stream whose header stamps are all zero. Zero header stamps in an otherwise stamped stream are
  dropped and counted; so are stamps more than `max_stamp_offset_s` from the stream's median
  header-minus-receive offset.
- streams are stable-sorted by stamp and de-duplicated (counted); camera frames stream, so instead
  of being reordered a frame that is not later than every kept frame before it is dropped (counted).
- NaN values are dropped and counted, never filled with zero.
- every connection is deserialised with a typestore built from *its own* embedded definition, so
  bags whose definitions disagree for one type name are read each with its own definition instead
  of the last one silently winning (what one `AnyReader` over all of them does). A connection with
  an empty definition is only an error when the map needs its topic.

Files become drives by folder, and within a folder by time: bags sorted by start time join the
current drive while they start no later than `join_gap_s` after its end (overlap or adjacency); a
longer pause starts a new drive.
"""

from __future__ import annotations

import contextlib
import enum
import fnmatch
import hashlib
import heapq
import logging
import math
import queue
import re
import struct
import threading
import tomllib
from collections.abc import Generator, Iterable, Iterator, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
import numpy.typing as npt
from rosbags.interfaces import Connection, MessageDefinitionFormat
from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag2 import Reader as Reader2
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from karnet_data.align import sort_and_dedupe
from karnet_data.config import to_dict
from karnet_data.errors import ConfigError, SourceError
from karnet_data.records import (
    ACCEL_COLUMNS,
    GNSS_COLUMNS,
    IMU_COLUMNS,
    IMU_ORIENTATION_COLUMNS,
    SPEED_COLUMNS,
    STEERING_COLUMNS,
    CameraFrame,
    Drive,
    DriveSignals,
    FloatArray,
    ImageArray,
    Int64Array,
    SourceFile,
    StampSource,
    Stream,
    sha256_file,
)
from karnet_data.sources.base import register_source

log = logging.getLogger(__name__)

BoolArray = npt.NDArray[np.bool_]
T = TypeVar("T")

# -------------------------------------------------------------------------------------------------
# The topic map
# -------------------------------------------------------------------------------------------------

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
IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
CAMERA_TYPES = (COMPRESSED_TYPE, IMAGE_TYPE)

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


# -------------------------------------------------------------------------------------------------
# Finding bags and grouping them into drives
# -------------------------------------------------------------------------------------------------

ROS2_SUFFIXES = (".mcap", ".db3")


@dataclass(frozen=True, kw_only=True)
class BagFile:
    """One bag (a ROS1 file, a ROS2 folder or storage file) with its span from the index."""

    path: str
    start_ns: int
    end_ns: int
    message_count: int
    files: tuple[SourceFile, ...]  # the file itself; for a ROS2 folder, metadata.yaml and storage files


def find_bag_paths(inputs: Sequence[Path]) -> list[Path]:
    """Expand files and folders into bag paths, sorted; bad paths are a SourceError naming them."""
    if not inputs:
        raise SourceError("no input given; pass one or more .bag files, ROS2 bag folders or folders of bags")
    found: list[Path] = []
    for path in inputs:
        found.extend(_expand(path))
    return sorted(set(found))


def _expand(path: Path) -> list[Path]:
    if not path.exists():
        raise SourceError(f"{path} does not exist; pass a .bag file, a ROS2 bag folder or a folder of bags")
    if path.name.endswith(".bag.active"):
        raise SourceError(
            f"{path} is an unfinished recording (.bag.active, no index): reindex it with "
            f"`rosbag reindex {path}`, rename it to end in .bag, and retry; or leave it out"
        )
    if path.is_file():
        if path.suffix == ".bag" or path.suffix in ROS2_SUFFIXES:
            return [path]
        raise SourceError(f"{path} is not a bag (.bag, .mcap, .db3 or a ROS2 bag folder)")
    if (path / "metadata.yaml").is_file():
        return [path]
    bags = [p for p in _walk(path)]
    if not bags:
        raise SourceError(f"{path}: no .bag, .mcap or ROS2 bag folder found in this folder")
    return bags


def _walk(folder: Path) -> Iterator[Path]:
    for child in sorted(folder.iterdir()):
        if child.is_dir():
            yield from ([child] if (child / "metadata.yaml").is_file() else _walk(child))
        elif child.name.endswith(".bag.active"):
            yield from _expand(child)  # raises: an unfinished recording would silently shorten a drive
        elif child.suffix == ".bag" or (child.suffix in ROS2_SUFFIXES and not _in_ros2_dir(child)):
            yield child


def _in_ros2_dir(path: Path) -> bool:
    return (path.parent / "metadata.yaml").is_file()


def open_reader(path: Path) -> Reader1 | Reader2:
    """An opened rosbags reader; failures are one-line SourceErrors naming the file and the fix."""
    reader: Reader1 | Reader2
    try:
        reader = Reader1(path) if path.suffix == ".bag" else Reader2(path)
        reader.open()
    except Exception as err:  # rosbags raises ReaderError, OSError, ValueError, struct.error ...
        raise SourceError(_open_error(path, err)) from None
    return reader


def _open_error(path: Path, err: Exception) -> str:
    text = str(err) or type(err).__name__
    if "not indexed" in text or "damaged" in text or "Could not read" in text or "Got only" in text:
        fix = f"the recording was interrupted or cut short: `rosbag reindex {path}` (ROS1)"
    elif "empty" in text:
        fix = "the file is empty: leave it out"
    else:
        fix = "check that it is a complete ROS1 bag (format 2.0), ROS2 bag folder or MCAP file"
    return f"cannot open bag {path}: {text}; {fix}, or leave it out"


def scan_bag(path: Path, *, digest: bool = True) -> BagFile:
    """Span and message count from the bag's index (cheap), plus size and sha256 of the file(s)."""
    reader = open_reader(path)
    try:
        start, end, count = reader.start_time, reader.end_time, reader.message_count
    finally:
        reader.close()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    return BagFile(
        path=str(path),
        start_ns=start if count else 0,
        end_ns=end if count else 0,
        message_count=count,
        files=tuple(
            SourceFile(path=str(f), sha256=sha256_file(f) if digest else "", size=f.stat().st_size)
            for f in files
        ),
    )


def group_drives(bags: Sequence[BagFile], join_gap_s: float) -> list[list[BagFile]]:
    """Bags by folder, then by time: a bag joins while it starts <= join_gap_s after the end."""
    by_folder: dict[str, list[BagFile]] = {}
    for bag in bags:
        by_folder.setdefault(str(Path(bag.path).parent), []).append(bag)
    gap_ns = round(join_gap_s * 1e9)
    groups: list[list[BagFile]] = []
    for folder in sorted(by_folder):
        current: list[BagFile] = []
        end_ns = 0
        for bag in sorted(by_folder[folder], key=lambda b: (b.start_ns, b.path)):
            if current and bag.start_ns > end_ns + gap_ns:
                groups.append(current)
                current = []
            end_ns = max(end_ns, bag.end_ns) if current else bag.end_ns
            current.append(bag)
        groups.append(current)
    return groups


def drive_ids(groups: Sequence[Sequence[BagFile]]) -> list[str]:
    """`FOLDER-STEM` per drive (the first bag name in sorted order), unique with a hash if needed."""

    def base(group: Sequence[BagFile]) -> str:
        first = min(Path(b.path) for b in group)
        stem = first.name.removesuffix(first.suffix) if first.suffix else first.name
        return _safe_id(f"{first.parent.name}-{stem}" if first.parent.name else stem)

    bases = [base(g) for g in groups]
    ids = []
    for name, group in zip(bases, groups, strict=True):
        if bases.count(name) > 1:
            name += "-" + hashlib.sha256(str(Path(group[0].path).parent).encode()).hexdigest()[:8]
        ids.append(name)
    return ids


def _safe_id(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "drive"


# -------------------------------------------------------------------------------------------------
# Reading the bags of one drive
# -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Message:
    connection: Connection
    receive_ns: int
    raw: bytes
    path: str
    ros1: bool


class BagSet:
    """The open readers of a drive's bags: topics, merged messages, per-connection deserialisers."""

    def __init__(self, paths: Sequence[str]) -> None:
        self._stack = ExitStack()
        self._readers: dict[str, Reader1 | Reader2] = {}
        self._stores: dict[tuple[str, str, str], Typestore] = {}
        try:
            for path in paths:
                reader = open_reader(Path(path))
                self._stack.callback(reader.close)
                self._readers[path] = reader
        except BaseException:
            self._stack.close()
            raise

    def __enter__(self) -> BagSet:
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def topics(self) -> dict[str, list[tuple[str, Connection]]]:
        """Topic -> (bag path, connection) for every connection with messages."""
        out: dict[str, list[tuple[str, Connection]]] = {}
        for path, reader in self._readers.items():
            for conn in reader.connections:
                if conn.msgcount != 0:
                    out.setdefault(conn.topic, []).append((path, conn))
        return out

    def messages(self, selected: Sequence[tuple[str, Connection]]) -> Iterator[Message]:
        """Messages of the selected connections of all bags, merged by receive time."""
        by_path: dict[str, list[Connection]] = {}
        for path, conn in selected:
            by_path.setdefault(path, []).append(conn)
        streams = [self._read(path, conns) for path, conns in sorted(by_path.items())]
        yield from heapq.merge(*streams, key=lambda m: m.receive_ns)

    def _read(self, path: str, conns: list[Connection]) -> Iterator[Message]:
        ros1 = isinstance(self._readers[path], Reader1)
        try:
            for conn, t_ns, raw in self._readers[path].messages(connections=conns):
                yield Message(conn, t_ns, raw, path, ros1)
        except SourceError:
            raise
        except Exception as err:
            raise SourceError(
                f"bag {path} is damaged ({err or type(err).__name__}); reindex or re-copy it, or leave it out"
            ) from None

    def deserialize(self, msg: Message) -> Any:
        store = self._store(msg.path, msg.connection)
        if msg.ros1:
            return store.deserialize_ros1(msg.raw, msg.connection.msgtype)
        return store.deserialize_cdr(msg.raw, msg.connection.msgtype)

    def check_definition(self, path: str, conn: Connection) -> None:
        """Raise a SourceError now if `conn` cannot be deserialised (empty or wrong definition)."""
        self._store(path, conn)

    def _store(self, path: str, conn: Connection) -> Typestore:
        key = (conn.msgtype, conn.msgdef.data, conn.digest)
        if key not in self._stores:
            self._stores[key] = _typestore_for(path, conn, ros1=isinstance(self._readers[path], Reader1))
        return self._stores[key]


def _typestore_for(path: str, conn: Connection, *, ros1: bool) -> Typestore:
    """A typestore with `conn`'s own definition; the ROS default for an empty one if it matches."""
    defn = conn.msgdef
    store = get_typestore(Stores.EMPTY)
    try:
        if defn.format == MessageDefinitionFormat.MSG and defn.data.strip():
            store.register(get_types_from_msg(defn.data, conn.msgtype))
        elif defn.format == MessageDefinitionFormat.IDL and defn.data.strip():
            store.register(_idl_types(defn.data))
        else:
            store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.LATEST)
    except Exception as err:
        raise SourceError(
            f"bag {path}: topic {conn.topic} ({conn.msgtype}) has an unreadable message definition "
            f"({err}); leave the topic out of the topic map or re-record it"
        ) from None
    if ros1:
        _check_md5(path, conn, store)
    return store


def _idl_types(data: str) -> dict[str, Any]:
    sep = "=" * 80 + "\n"
    if not data.startswith(f"{sep}IDL: "):
        return dict(get_types_from_idl(data))
    types: dict[str, Any] = {}
    for part in data.split(sep)[1:]:
        types.update(get_types_from_idl(part.split("\n", 1)[1]))
    return types


def _check_md5(path: str, conn: Connection, store: Typestore) -> None:
    empty = not conn.msgdef.data.strip()
    try:
        have = store.generate_msgdef(conn.msgtype)[1]
    except Exception:
        have = ""
    if have != conn.digest:
        what = "an empty message definition" if empty else f"a definition whose MD5 is {have}"
        raise SourceError(
            f"bag {path}: topic {conn.topic} ({conn.msgtype}, md5 {conn.digest}) has {what}; "
            "it cannot be decoded: leave the topic out of the topic map, or rewrite the bag with "
            "the right definition (e.g. `rosbag fix`)"
        )


def read_field(message: Any, path: str) -> Any:
    """`twist.linear.x` or `position_covariance[0]` of a deserialised message."""
    value = message
    for part in path.split("."):
        name, _, index = part.partition("[")
        value = getattr(value, name)
        if index:
            value = value[int(index.rstrip("]"))]
    return value


def header_stamp_ns(message: Any) -> int:
    """`header.stamp` as int64 ns (0 where the message has no header)."""
    header = getattr(message, "header", None)
    if header is None:
        return 0
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


_STAMP = struct.Struct("<4xLL")  # std_msgs/Header (ROS1): seq, stamp.sec, stamp.nsec
_STAMP_CDR_LE = struct.Struct("<4xlL")  # CDR encapsulation header, then stamp.sec, stamp.nanosec
_STAMP_CDR_BE = struct.Struct(">4xlL")


def raw_header_stamp_ns(raw: bytes, *, ros1: bool) -> int:
    """Header stamp of a message whose first field is a std_msgs/Header, without deserialising.

    0 (no stamp) for a message too short to hold one; decoding it later gives a corrupt frame.
    """
    if len(raw) < 12:
        return 0
    if ros1:
        sec, nsec = _STAMP.unpack_from(raw)
        return int(sec) * 1_000_000_000 + int(nsec)
    # byte 1 of the CDR encapsulation header: 0 big endian, 1 little endian
    sec, nsec = (_STAMP_CDR_LE if raw[1] & 1 else _STAMP_CDR_BE).unpack_from(raw)
    return int(sec) * 1_000_000_000 + int(nsec)


# -------------------------------------------------------------------------------------------------
# Stamps: clock choice, outliers, sorting, duplicates
# -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StampChoice:
    """Chosen stamps of a stream and which samples have a usable one."""

    t_ns: Int64Array
    valid: BoolArray
    source: StampSource
    counts: dict[str, int]


def choose_stamps(
    name: str, header_ns: Int64Array, receive_ns: Int64Array, clock: Clock, max_offset_s: float
) -> StampChoice:
    """Header stamps unless all are zero (then receive time); zero and outlying headers invalid."""
    if clock == Clock.RECEIVE or not np.any(header_ns != 0):
        return StampChoice(receive_ns, np.ones(len(receive_ns), bool), StampSource.RECEIVE, {})
    nonzero = header_ns != 0
    offset = header_ns - receive_ns
    median = int(np.median(offset[nonzero]))
    outlier = nonzero & (np.abs(offset - median) > round(max_offset_s * 1e9))
    counts = {f"{name}_zero_stamp": int(np.count_nonzero(~nonzero))}
    counts[f"{name}_stamp_outlier"] = int(np.count_nonzero(outlier))
    return StampChoice(header_ns, nonzero & ~outlier, StampSource.HEADER, _nonzero(counts))


def strictly_increasing(t_ns: Int64Array, valid: BoolArray) -> tuple[BoolArray, dict[str, int]]:
    """Keep a valid stamp only when later than every valid stamp before it (for streamed frames)."""
    lowest = np.iinfo(np.int64).min
    masked = np.where(valid, t_ns, lowest)
    before = np.full(len(t_ns), lowest, dtype=np.int64)
    before[1:] = np.maximum.accumulate(masked)[:-1]
    keep = valid & (t_ns > before)
    counts = {
        "duplicate": int(np.count_nonzero(valid & (t_ns == before))),
        "nonmonotonic": int(np.count_nonzero(valid & (t_ns < before))),
    }
    return keep, counts


def clean_stream(
    name: str, t_ns: Int64Array, values: FloatArray, source: StampSource
) -> tuple[Stream, dict[str, int]]:
    """Drop rows with NaN in required columns, then stable-sort and de-duplicate (align's repair)."""
    columns = STREAM_COLUMNS[name]
    required = [columns.index(c) for c in REQUIRED_COLUMNS[name]]
    finite = np.all(np.isfinite(values[:, required]), axis=1)
    raw = Stream(name=name, t_ns=t_ns[finite], values=values[finite], columns=columns, stamp_source=source)
    stream, counts = sort_and_dedupe(raw)
    return stream, _nonzero({f"{name}_nan_dropped": int(np.count_nonzero(~finite)), **counts})


def _nonzero(counts: dict[str, int]) -> dict[str, int]:
    return {k: v for k, v in counts.items() if v}


def smoothed_derivative(t_ns: Int64Array, values: FloatArray, window_s: float) -> FloatArray:
    """Slope of the least-squares line through the samples within ±window_s/2 of each sample.

    Works on irregular stamps; NaN where fewer than 3 samples fall in the window.
    """
    t = (t_ns - t_ns[0]).astype(np.float64) / 1e9 if len(t_ns) else np.zeros(0)
    lo = np.searchsorted(t, t - window_s / 2, side="left")
    hi = np.searchsorted(t, t + window_s / 2, side="right")

    def window_sum(x: FloatArray) -> FloatArray:
        cum = np.concatenate(([0.0], np.cumsum(x)))
        return cum[hi] - cum[lo]

    tc = t - (t[0] if len(t) else 0.0)
    n = (hi - lo).astype(np.float64)
    st, sv = window_sum(tc), window_sum(values)
    var = window_sum(tc * tc) - st * st / np.maximum(n, 1)
    cov = window_sum(tc * values) - st * sv / np.maximum(n, 1)
    ok = (n >= 3) & (var > 1e-12)
    return np.where(ok, cov / np.where(ok, var, 1.0), np.nan)


# -------------------------------------------------------------------------------------------------
# Camera frames
# -------------------------------------------------------------------------------------------------

_GRAY_CONVERSIONS: dict[str, tuple[int, int | None]] = {
    # encoding -> (channels, cv2 conversion to gray or None)
    "mono8": (1, None),
    "8UC1": (1, None),
    "bgr8": (3, cv2.COLOR_BGR2GRAY),
    "8UC3": (3, cv2.COLOR_BGR2GRAY),
    "rgb8": (3, cv2.COLOR_RGB2GRAY),
    "bgra8": (4, cv2.COLOR_BGRA2GRAY),
    "8UC4": (4, cv2.COLOR_BGRA2GRAY),
    "rgba8": (4, cv2.COLOR_RGBA2GRAY),
}
_SIXTEEN_BIT = ("mono16", "16UC1")
SUPPORTED_ENCODINGS = (*_GRAY_CONVERSIONS, *_SIXTEEN_BIT)


def decode_compressed(data: npt.NDArray[np.uint8]) -> ImageArray | None:
    """JPEG/PNG bytes to grayscale; None when corrupt (a JPEG without its end marker is corrupt)."""
    buf = np.asarray(data, dtype=np.uint8)
    if len(buf) >= 2 and buf[0] == 0xFF and buf[1] == 0xD8 and not _has_jpeg_end(buf):
        return None
    image = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return None if image is None else np.ascontiguousarray(image, dtype=np.uint8)


def _has_jpeg_end(buf: npt.NDArray[np.uint8]) -> bool:
    tail = buf[-64:]
    nonzero = np.flatnonzero(tail)
    if len(nonzero) < 2:
        return False
    last = nonzero[-1]
    return bool(tail[last] == 0xD9 and last >= 1 and tail[last - 1] == 0xFF)


def decode_raw(message: Any, where: str) -> ImageArray | None:
    """A sensor_msgs/Image to grayscale by encoding, step and is_bigendian; None if corrupt."""
    encoding = str(message.encoding)
    height, width, step = int(message.height), int(message.width), int(message.step)
    data = np.asarray(message.data, dtype=np.uint8)
    if encoding in _SIXTEEN_BIT:
        rows = _rows(data, height, step, width * 2)
        if rows is None:
            return None
        wide = rows.view(">u2" if message.is_bigendian else "<u2")
        return (wide >> 8).astype(np.uint8)
    if encoding not in _GRAY_CONVERSIONS:
        raise SourceError(
            f"{where}: image encoding {encoding!r} is not supported (supported: "
            f"{', '.join(SUPPORTED_ENCODINGS)}); choose another camera topic in the topic map"
        )
    channels, conversion = _GRAY_CONVERSIONS[encoding]
    rows = _rows(data, height, step, width * channels)
    if rows is None:
        return None
    if conversion is None:
        return np.ascontiguousarray(rows)
    colour = np.ascontiguousarray(rows).reshape(height, width, channels)
    return np.asarray(cv2.cvtColor(colour, conversion), dtype=np.uint8)


def _rows(data: npt.NDArray[np.uint8], height: int, step: int, row_bytes: int) -> ImageArray | None:
    if height <= 0 or row_bytes <= 0 or step < row_bytes or len(data) < height * step:
        return None
    out: ImageArray = data[: height * step].reshape(height, step)[:, :row_bytes]
    return out


@dataclass(frozen=True)
class CameraPlan:
    """Which camera messages (in read order) become frames, and their stamps."""

    topic: str
    keep: BoolArray  # (M,) per camera message
    t_ns: Int64Array  # (N,) stamps of the kept messages
    source: StampSource
    counts: dict[str, int]


def plan_camera(
    topic: str, header_ns: Int64Array, receive_ns: Int64Array, clock: Clock, max_offset_s: float
) -> CameraPlan:
    choice = choose_stamps("camera", header_ns, receive_ns, clock, max_offset_s)
    keep, order_counts = strictly_increasing(choice.t_ns, choice.valid)
    counts = {**choice.counts, **{f"camera_{k}": v for k, v in order_counts.items()}}
    return CameraPlan(topic, keep, choice.t_ns[keep], choice.source, _nonzero(counts))


# -------------------------------------------------------------------------------------------------
# The drive
# -------------------------------------------------------------------------------------------------


@dataclass
class _Samples:
    """Raw samples of one stream as read: stamps and value rows."""

    topic: str
    msgtype: str
    fields: dict[str, str]
    header_ns: list[int] = field(default_factory=list)
    receive_ns: list[int] = field(default_factory=list)
    rows: list[list[float]] = field(default_factory=list)
    skipped: int = 0
    no_fix: int = 0
    orientation_unknown: int = 0


class RosbagDrive:
    """One drive: a time-merged set of bags read through a topic map. Picklable (plain data)."""

    def __init__(self, *, drive_id: str, files: Sequence[BagFile], topic_map: TopicMap) -> None:
        self._drive_id = drive_id
        self.files = tuple(files)
        self.topic_map = topic_map
        self._plan: CameraPlan | None = None  # cached by read_signals for iter_frames

    @property
    def drive_id(self) -> str:
        return self._drive_id

    def __repr__(self) -> str:
        return f"RosbagDrive({self._drive_id!r}, {len(self.files)} bag(s))"

    def source_files(self) -> list[SourceFile]:
        return [f for bag in self.files for f in bag.files]

    # -- signals -------------------------------------------------------------------------------

    def read_signals(self) -> DriveSignals:
        with BagSet([f.path for f in self.files]) as bags:
            topics = bags.topics()
            camera = self._camera_selection(topics, bags)
            selected = self._stream_selection(topics, bags)
            samples = {
                name: _Samples(spec.topic, conns[0][1].msgtype, self._fields(name, spec, conns[0][1]))
                for name, (spec, conns) in selected.items()
            }
            by_topic: dict[str, list[tuple[str, _Samples]]] = {}
            for name, s in samples.items():
                by_topic.setdefault(s.topic, []).append((name, s))
            wanted = list(camera[1]) if camera else []
            for _spec, conns in selected.values():
                wanted.extend(c for c in conns if c not in wanted)
            header_ns: list[int] = []
            receive_ns: list[int] = []
            for msg in bags.messages(wanted):
                topic = msg.connection.topic
                if camera is not None and topic == camera[0]:
                    header_ns.append(raw_header_stamp_ns(msg.raw, ros1=msg.ros1))
                    receive_ns.append(msg.receive_ns)
                if topic in by_topic:
                    self._add_samples(by_topic[topic], msg, bags)
        signals = self._signals(camera[0] if camera else None, header_ns, receive_ns, samples)
        if differing := _differing_definitions(wanted):
            signals.notes["definitions_differ"] = differing
        return signals

    def _camera_topics(self) -> tuple[tuple[str, ...], str | None]:
        names = {n for f in self.files for n in (Path(f.path).name, Path(f.path).parent.name)}
        return self.topic_map.camera.candidates(sorted(names))

    def _camera_selection(
        self, topics: dict[str, list[tuple[str, Connection]]], bags: BagSet
    ) -> tuple[str, list[tuple[str, Connection]]] | None:
        candidates, _swap = self._camera_topics()
        for topic in candidates:
            if topic in topics:
                conns = topics[topic]
                for path, conn in conns:
                    if conn.msgtype not in CAMERA_TYPES:
                        raise SourceError(
                            f"bag {path}: camera topic {topic} has type {conn.msgtype}; a camera "
                            f"topic must be {' or '.join(CAMERA_TYPES)}: fix the topic map"
                        )
                    bags.check_definition(path, conn)
                return topic, conns
        if self.topic_map.camera.required:
            raise SourceError(self._missing("camera", candidates, topics))
        return None

    def _stream_selection(
        self, topics: dict[str, list[tuple[str, Connection]]], bags: BagSet
    ) -> dict[str, tuple[TopicSpec, list[tuple[str, Connection]]]]:
        selected = {}
        for name, spec in self.topic_map.streams.items():
            found = next((t for t in spec.topics if t.topic in topics), None)
            if found is None:
                if spec.required:
                    raise SourceError(self._missing(name, [t.topic for t in spec.topics], topics))
                continue
            conns = topics[found.topic]
            for path, conn in conns:
                bags.check_definition(path, conn)
            selected[name] = (found, conns)
        return selected

    def _missing(self, name: str, candidates: Sequence[str], topics: dict[str, Any]) -> str:
        files = ", ".join(f.path for f in self.files)
        have = ", ".join(sorted(topics)) or "none"
        return (
            f"drive {self.drive_id} ({files}): no {name} topic ({' or '.join(candidates)}); "
            f"topics found: {have}. Add the bags that hold it, or fix the topic map "
            "(`karnet inspect BAG --topic-map` prints a starter)"
        )

    def _fields(self, name: str, spec: TopicSpec, conn: Connection) -> dict[str, str]:
        fields = spec.fields or DEFAULT_FIELDS.get((name, conn.msgtype), {})
        missing = [c for c in STREAM_COLUMNS[name] if c not in fields]
        needed = [c for c in missing if c in REQUIRED_COLUMNS[name]]
        if needed:
            raise SourceError(
                f"topic map {self.topic_map.name!r}: stream {name} topic {spec.topic} "
                f"({conn.msgtype}) names no field for {needed}; add them to its fields table"
            )
        return fields

    def _add_samples(self, targets: list[tuple[str, _Samples]], msg: Message, bags: BagSet) -> None:
        try:
            message = bags.deserialize(msg)
        except Exception as err:  # a message that does not deserialise: a counted skip
            log.warning("bag %s: skipped an undecodable %s message: %s", msg.path, msg.connection.topic, err)
            for _name, s in targets:
                s.skipped += 1
            return
        for name, s in targets:
            _add_sample(name, s, message, msg)

    def _signals(
        self,
        camera_topic: str | None,
        header_ns: list[int],
        receive_ns: list[int],
        samples: dict[str, _Samples],
    ) -> DriveSignals:
        opts = self.topic_map.options
        counts: dict[str, int] = {}
        notes: dict[str, str] = {}
        if camera_topic is not None:
            self._plan = plan_camera(
                camera_topic,
                np.array(header_ns, np.int64),
                np.array(receive_ns, np.int64),
                self.topic_map.camera.clock,
                opts.max_stamp_offset_s,
            )
            counts.update(self._plan.counts)
            notes["camera_topic"] = camera_topic
            _, swap = self._camera_topics()
            if swap:
                notes["camera_swap"] = swap
        streams: dict[str, Stream] = {}
        for name, s in samples.items():
            stream, c = self._build_stream(name, s)
            counts.update(c)
            notes[f"{name}_topic"] = s.topic
            if stream.stamp_source == StampSource.RECEIVE:
                notes[f"{name}_stamp_source"] = "receive"
            streams[name] = stream
        self._finish_accel(streams, samples, counts, notes)
        if "gnss" in streams:
            counts.update(_gnss_gaps(streams["gnss"], opts.gnss_max_gap_s, notes))
        if "imu" in streams:
            _imu_warnings(streams["imu"], notes)
        for name in STREAM_NAMES:
            if name not in streams:
                notes.setdefault(f"{name}_topic", "absent")
        plan = self._plan
        return DriveSignals(
            camera_t_ns=plan.t_ns if plan else np.zeros(0, np.int64),
            camera_stamp_source=plan.source if plan else StampSource.HEADER,
            streams=streams,
            notes=notes,
            counts=counts,
        )

    def _build_stream(self, name: str, s: _Samples) -> tuple[Stream, dict[str, int]]:
        opts = self.topic_map.options
        spec = self.topic_map.streams[name]
        header = np.array(s.header_ns, np.int64)
        receive = np.array(s.receive_ns, np.int64)
        values = np.array(s.rows, np.float64).reshape(len(s.rows), len(STREAM_COLUMNS[name]))
        choice = choose_stamps(name, header, receive, spec.clock, opts.max_stamp_offset_s)
        values = self._convert(name, values[choice.valid])
        stream, counts = clean_stream(name, choice.t_ns[choice.valid], values, choice.source)
        extra = {
            f"{name}_undecodable": s.skipped,
            f"{name}_no_fix": s.no_fix,
            f"{name}_orientation_unknown": s.orientation_unknown,
        }
        return stream, {**choice.counts, **counts, **_nonzero(extra)}

    def _convert(self, name: str, values: FloatArray) -> FloatArray:
        opts = self.topic_map.options
        if name == "steering":
            return values * (opts.steering_sign / opts.steering_ratio)
        if name == "imu" and opts.imu_axes != ("x", "y", "z"):
            return _remap_axes(values, opts.imu_axes)
        return values

    def _finish_accel(
        self,
        streams: dict[str, Stream],
        samples: dict[str, _Samples],
        counts: dict[str, int],
        notes: dict[str, str],
    ) -> None:
        opts = self.topic_map.options
        if "accel" in streams:
            s = samples["accel"]
            notes["accel_source"] = f"{s.topic} {s.fields['accel_mps2']}"
            return
        speed = streams.get("speed")
        if not opts.accel_from_speed or speed is None or len(speed) < 3:
            return
        accel = smoothed_derivative(speed.t_ns, speed.column("speed_mps"), opts.accel_window_s)
        ok = np.isfinite(accel)
        streams["accel"] = Stream(
            name="accel",
            t_ns=speed.t_ns[ok],
            values=accel[ok, None],
            columns=ACCEL_COLUMNS,
            stamp_source=speed.stamp_source,
        )
        if not ok.all():
            counts["accel_nan_dropped"] = int(np.count_nonzero(~ok))
        s = samples["speed"]
        notes["accel_source"] = (
            f"derivative of {s.topic} {s.fields['speed_mps']} "
            f"(local linear fit over {opts.accel_window_s:g} s)"
        )
        notes["accel_topic"] = "derived"

    # -- frames --------------------------------------------------------------------------------

    def iter_frames(self) -> Iterator[CameraFrame]:
        plan = self._plan or self._camera_plan_only()
        if plan is None:
            return
        with BagSet([f.path for f in self.files]) as bags:
            conns = bags.topics().get(plan.topic, [])
            kept = iter(plan.t_ns)
            for index, msg in enumerate(prefetched(bags.messages(conns))):
                if index >= len(plan.keep):
                    break
                if plan.keep[index]:
                    yield CameraFrame(int(next(kept)), _decode(bags, msg))

    def _camera_plan_only(self) -> CameraPlan | None:
        with BagSet([f.path for f in self.files]) as bags:
            selection = self._camera_selection(bags.topics(), bags)
            if selection is None:
                return None
            topic, conns = selection
            header, receive = [], []
            for msg in bags.messages(conns):
                header.append(raw_header_stamp_ns(msg.raw, ros1=msg.ros1))
                receive.append(msg.receive_ns)
        self._plan = plan_camera(
            topic,
            np.array(header, np.int64),
            np.array(receive, np.int64),
            self.topic_map.camera.clock,
            self.topic_map.options.max_stamp_offset_s,
        )
        return self._plan


def prefetched(items: Iterator[T], depth: int = 32) -> Generator[T, None, None]:
    """`items` read ahead by a thread, at most `depth` messages ahead.

    Chunk decompression (bz2, lz4) releases the GIL, so reading the bag overlaps with decoding the
    frames in the caller. Errors of the reader surface in the caller; closing stops the thread.
    """
    ahead: queue.Queue[tuple[T] | BaseException | None] = queue.Queue(maxsize=depth)  # None: the end
    stop = threading.Event()

    def read() -> None:
        try:
            for item in items:
                if stop.is_set():
                    return
                ahead.put((item,))
        except BaseException as err:  # handed to the caller, which raises it
            ahead.put(err)
        finally:
            ahead.put(None)

    thread = threading.Thread(target=read, name="bag-prefetch", daemon=True)
    thread.start()
    try:
        while (item := ahead.get()) is not None:
            if isinstance(item, BaseException):
                raise item
            yield item[0]
    finally:
        stop.set()
        while thread.is_alive():  # unblock a reader waiting on a full queue, then let it finish
            with contextlib.suppress(queue.Empty):
                ahead.get(timeout=0.01)
        thread.join()


def _add_sample(name: str, s: _Samples, message: Any, msg: Message) -> None:
    """Append one message's stamps and values to `s`, or count why it was skipped."""
    try:
        row = [
            float(read_field(message, s.fields[c])) if c in s.fields else math.nan
            for c in STREAM_COLUMNS[name]
        ]
    except (AttributeError, IndexError, TypeError, ValueError) as err:
        raise SourceError(
            f"bag {msg.path}: topic {s.topic} ({s.msgtype}): cannot read the fields of stream "
            f"{name} ({err}); fix its fields in the topic map (`karnet inspect BAG --topic-map`)"
        ) from None
    if s.msgtype == NAVSATFIX_TYPE and int(message.status.status) < 0:
        s.no_fix += 1
        return
    if name == "imu" and _orientation_unknown(message, s.msgtype, row):
        row[6:10] = [math.nan] * 4
        s.orientation_unknown += 1
    s.header_ns.append(header_stamp_ns(message))
    s.receive_ns.append(msg.receive_ns)
    s.rows.append(row)


def _decode(bags: BagSet, msg: Message) -> ImageArray | None:
    where = f"bag {msg.path}: topic {msg.connection.topic}"
    try:
        message = bags.deserialize(msg)
    except Exception as err:
        log.warning("%s: skipped an undecodable frame: %s", where, err)
        return None
    if msg.connection.msgtype == COMPRESSED_TYPE:
        return decode_compressed(message.data)
    return decode_raw(message, where)


def _differing_definitions(selected: Sequence[tuple[str, Connection]]) -> str:
    """Types read with more than one definition (each bag with its own), for the notes."""
    digests: dict[str, set[str]] = {}
    for _path, conn in selected:
        digests.setdefault(conn.msgtype, set()).add(conn.digest or conn.msgdef.data)
    differing = sorted(t for t, d in digests.items() if len(d) > 1)
    for msgtype in differing:
        log.info(
            "%s has %d definitions in these bags; each read with its own", msgtype, len(digests[msgtype])
        )
    return ", ".join(differing)


def _imu_warnings(imu: Stream, notes: dict[str, str]) -> None:
    rates = imu.values[:, 3:6]
    if len(imu) and not np.any(rates):
        notes["imu_warning"] = "angular velocity identically zero"
        log.warning("IMU %s: angular velocity is identically zero", notes.get("imu_topic", ""))


def _orientation_unknown(message: Any, msgtype: str, row: list[float]) -> bool:
    if msgtype == IMU_TYPE and float(message.orientation_covariance[0]) == -1.0:
        return True
    q = row[6:10]
    return all(math.isfinite(v) for v in q) and sum(v * v for v in q) < 0.25


def _remap_axes(values: FloatArray, axes: tuple[str, str, str]) -> FloatArray:
    out = values.copy()
    for block in (0, 3):  # specific force, then angular rate
        for i, axis in enumerate(axes):
            sign = -1.0 if axis.startswith("-") else 1.0
            out[:, block + i] = sign * values[:, block + "xyz".index(axis[-1])]
    return out


def _gnss_gaps(gnss: Stream, max_gap_s: float, notes: dict[str, str]) -> dict[str, int]:
    if len(gnss) < 2:
        return {}
    gaps_s = np.diff(gnss.t_ns) / 1e9
    notes["gnss_longest_gap_s"] = f"{float(gaps_s.max()):.3f}"
    n = int(np.count_nonzero(gaps_s > max_gap_s))
    return {"gnss_gap": n} if n else {}


# -------------------------------------------------------------------------------------------------
# The source
# -------------------------------------------------------------------------------------------------


class RosbagSource:
    """Bags (files or folders) read through a topic map; one drive per folder and time group."""

    name = "rosbag"

    def __init__(
        self,
        inputs: Sequence[Path | str],
        topic_map: TopicMap,
        *,
        join_gap_s: float = 5.0,
        expected_sha256: dict[str, str] | None = None,
    ) -> None:
        if not join_gap_s >= 0:
            raise ConfigError(f"join_gap_s must be >= 0, got {join_gap_s}")
        self.inputs = [Path(p) for p in inputs]
        self.topic_map = topic_map
        self.join_gap_s = float(join_gap_s)
        self._expected = expected_sha256
        self._drives: list[RosbagDrive] | None = None

    def drives(self) -> list[Drive]:
        return list(self._scan())

    def describe(self) -> dict[str, Any]:
        files = [f for d in self._scan() for f in d.source_files()]
        return {
            "inputs": [str(p) for p in self.inputs],
            "files": sorted(
                ({"path": f.path, "sha256": f.sha256, "size": f.size} for f in files),
                key=lambda f: f["path"],
            ),
            "join_gap_s": self.join_gap_s,
            "topic_map": topic_map_to_dict(self.topic_map),
        }

    def _scan(self) -> list[RosbagDrive]:
        if self._drives is None:
            self._drives = self._build_drives()
        return self._drives

    def _build_drives(self) -> list[RosbagDrive]:
        bags = [scan_bag(p) for p in find_bag_paths(self.inputs)]
        self._check_expected(bags)
        empty = [b for b in bags if b.message_count == 0]
        for bag in empty:
            log.warning("bag %s has no messages; left out", bag.path)
        bags = [b for b in bags if b.message_count]
        if not bags:
            names = ", ".join(b.path for b in empty)
            raise SourceError(f"no messages in any input bag ({names}); pass bags that hold recordings")
        groups = group_drives(bags, self.join_gap_s)
        drives = [
            RosbagDrive(drive_id=i, files=g, topic_map=self.topic_map)
            for i, g in zip(drive_ids(groups), groups, strict=True)
        ]
        return sorted(drives, key=lambda d: d.drive_id)

    def _check_expected(self, bags: Iterable[BagFile]) -> None:
        if self._expected is None:
            return
        have = {f.path: f.sha256 for b in bags for f in b.files}
        for path, sha in sorted(self._expected.items()):
            if path not in have:
                raise SourceError(f"recorded input {path} is missing; restore it to rebuild this dataset")
            if have[path] != sha:
                raise SourceError(
                    f"input {path} changed since the dataset was built (sha256 "
                    f"{have[path][:12]}..., recorded {sha[:12]}...); restore it to rebuild"
                )


def source_from_description(described: dict[str, Any]) -> RosbagSource:
    """Rebuild a RosbagSource from its `describe()` output, checking the input digests."""
    return RosbagSource(
        described["inputs"],
        parse_topic_map(described["topic_map"], "recorded topic map"),
        join_gap_s=float(described["join_gap_s"]),
        expected_sha256={f["path"]: f["sha256"] for f in described["files"]},
    )


register_source("rosbag", source_from_description)
