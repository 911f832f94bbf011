"""What is in a set of bags: the library part of `karnet inspect`.

Per bag: topics, types, message counts, rates, time span and chunk compression; for all of them: how
the source would group the files into drives, which topics of a topic map (the Udacity preset by
default) were found, and a starter topic map for bags that need their own.

Everything comes from the bags' indexes and connection records (no message is decoded), so inspecting
a 4 GB bag takes a moment. ROS2 storages keep no per-topic times: their rates are over the bag span.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader
from rosbags.interfaces import Connection
from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag1 import reader as reader1_module
from rosbags.rosbag2 import Reader as Reader2

from karnet_data.sources.rosbag.bag_files import drive_ids, find_bag_paths, group_drives, scan_bag
from karnet_data.sources.rosbag.bag_reader import open_reader
from karnet_data.sources.rosbag.camera import CAMERA_TYPES, COMPRESSED_TYPE
from karnet_data.sources.rosbag.topic_map import IMU_TYPE, MANDATORY, NAVSATFIX_TYPE, STREAM_NAMES, TopicMap


@dataclass(frozen=True)
class TopicReport:
    topic: str
    msgtype: str
    count: int
    rate_hz: float | None  # messages per second of receive time; None for fewer than 2
    first_ns: int | None
    last_ns: int | None
    definition: str  # "embedded", "empty" or "none" (a ROS2 bag without definitions)


@dataclass(frozen=True)
class BagReport:
    path: str
    kind: str  # "ros1", "ros2", or "mcap, profile '...'" for an MCAP file that is not a ROS bag
    compression: str  # ROS1 chunk compression(s): "none", "lz4", "bz2"; ROS2: its format or "none"
    start_ns: int
    end_ns: int
    message_count: int
    topics: list[TopicReport]

    @property
    def duration_s(self) -> float:
        return max(self.end_ns - self.start_ns, 0) / 1e9


@dataclass(frozen=True)
class StreamMatch:
    """Which candidate topic of a topic-map stream the bags hold (the first one present is used)."""

    stream: str
    candidates: tuple[str, ...]
    found: str | None
    required: bool


@dataclass(frozen=True)
class InspectReport:
    bags: list[BagReport]
    drives: list[tuple[str, list[str]]]  # drive id and its bag paths, as the source groups them
    topic_map: str
    matches: list[StreamMatch]
    not_ros: list[BagReport] = field(default_factory=list)  # MCAP files of another profile (karnet's export)

    def topic_types(self) -> dict[str, str]:
        return {t.topic: t.msgtype for bag in self.bags for t in bag.topics}


def inspect_bags(paths: Sequence[Path], topic_map: TopicMap, *, join_gap_s: float = 5.0) -> InspectReport:
    """Report on the bags found under `paths`; errors are SourceErrors naming the bad file."""
    found = find_bag_paths(paths)
    not_ros = [r for r in map(_mcap_report, found) if r is not None]
    bag_paths = [p for p in found if str(p) not in {r.path for r in not_ros}]
    if not bag_paths:
        return InspectReport([], [], topic_map.name, _matches(topic_map, set()), not_ros)
    bags = [_report(p) for p in bag_paths]
    spans = [scan_bag(p, digest=False) for p in bag_paths]
    groups = group_drives([s for s in spans if s.message_count], join_gap_s)
    drives = sorted((i, [b.path for b in g]) for i, g in zip(drive_ids(groups), groups, strict=True))
    present = {t.topic for bag in bags for t in bag.topics if t.count}
    return InspectReport(bags, drives, topic_map.name, _matches(topic_map, present), not_ros)


def _mcap_report(path: Path) -> BagReport | None:
    """Channels, schemas and counts of an MCAP file whose profile is not ROS (None: a ROS bag).

    karnet's own exports are such files (profile "", JSON messages): listed here from the MCAP
    summary, since rosbags refuses them ("Profile is not ros2").
    """
    if path.suffix != ".mcap" or not path.is_file():
        return None
    try:
        with path.open("rb") as stream:
            reader = make_reader(stream)
            profile = reader.get_header().profile
            if profile in ("ros1", "ros2"):
                return None
            summary = reader.get_summary()
    except Exception:  # not readable as MCAP: the bag reader names the problem
        return None
    if summary is None or summary.statistics is None:
        return BagReport(str(path), f"mcap, profile {profile!r}", "unknown", 0, 0, 0, [])
    stats = summary.statistics
    compression = sorted({c.compression or "none" for c in summary.chunk_indexes}) or ["none"]
    span_s = max(stats.message_end_time - stats.message_start_time, 0) / 1e9
    topics = []
    for channel_id, channel in summary.channels.items():
        count = stats.channel_message_counts.get(channel_id, 0)
        schema = summary.schemas.get(channel.schema_id)
        name = f"{schema.name if schema else '(no schema)'} ({channel.message_encoding})"
        rate = (count - 1) / span_s if count > 1 and span_s > 0 else None
        encoding = schema.encoding if schema else "none"
        topics.append(TopicReport(channel.topic, name, count, rate, None, None, encoding))
    return BagReport(
        path=str(path),
        kind=f"mcap, profile {profile!r}",
        compression=", ".join(compression),
        start_ns=stats.message_start_time,
        end_ns=stats.message_end_time,
        message_count=stats.message_count,
        topics=sorted(topics, key=lambda t: t.topic),
    )


def _report(path: Path) -> BagReport:
    reader = open_reader(path)
    try:
        topics = [_topic(reader, conns) for conns in _by_topic(reader.connections).values()]
        count = reader.message_count
        return BagReport(
            path=str(path),
            kind="ros1" if isinstance(reader, Reader1) else "ros2",
            compression=_compression(reader),
            start_ns=reader.start_time if count else 0,
            end_ns=reader.end_time if count else 0,
            message_count=count,
            topics=sorted(topics, key=lambda t: t.topic),
        )
    finally:
        reader.close()


def _by_topic(connections: Sequence[Connection]) -> dict[str, list[Connection]]:
    out: dict[str, list[Connection]] = {}
    for conn in connections:
        out.setdefault(conn.topic, []).append(conn)
    return out


def _topic(reader: Reader1 | Reader2, conns: list[Connection]) -> TopicReport:
    count = sum(max(c.msgcount, 0) for c in conns)
    first, last = _span(reader, conns)
    rate = None
    if count > 1 and first is not None and last is not None and last > first:
        rate = (count - 1) / ((last - first) / 1e9)
    defn = conns[0].msgdef
    definition = "embedded" if defn.data.strip() else ("none" if defn.format.name == "NONE" else "empty")
    return TopicReport(conns[0].topic, conns[0].msgtype, count, rate, first, last, definition)


def _span(reader: Reader1 | Reader2, conns: list[Connection]) -> tuple[int | None, int | None]:
    """First and last receive time of a topic: from the ROS1 index, the bag span for ROS2."""
    if isinstance(reader, Reader2):
        return (reader.start_time, reader.end_time) if reader.message_count else (None, None)
    entries = [reader.indexes[c.id] for c in conns if reader.indexes.get(c.id)]
    if not entries:
        return None, None
    return min(e[0].time for e in entries), max(e[-1].time for e in entries)


def _compression(reader: Reader1 | Reader2) -> str:
    if isinstance(reader, Reader2):
        return str(reader.compression_format or "none")
    names = {id(f): name for name, f in getattr(reader1_module, "decompressors", {}).items()}
    found = sorted({names.get(id(c.decompressor), "unknown") for c in reader.chunks.values()})
    return ", ".join(found) or "none"


def _matches(topic_map: TopicMap, present: set[str]) -> list[StreamMatch]:
    camera = topic_map.camera
    choices = camera.choices or {"camera": camera.topics}
    matches = [
        StreamMatch(
            "camera" if not camera.choices else f"camera ({name})",
            topics,
            next((t for t in topics if t in present), None),
            camera.required and (not camera.choices or name == camera.choice),
        )
        for name, topics in sorted(choices.items())
    ]
    for name in STREAM_NAMES:
        if name in topic_map.streams:
            spec = topic_map.streams[name]
            candidates = tuple(t.topic for t in spec.topics)
            found = next((t for t in candidates if t in present), None)
            matches.append(StreamMatch(name, candidates, found, spec.required))
    return matches


# --- a starter topic map ------------------------------------------------------------------------

# (stream, message type) -> fields, for types whose meaning is known.
_KNOWN_FIELDS: dict[tuple[str, str], dict[str, str]] = {
    ("speed", "geometry_msgs/msg/TwistStamped"): {"speed_mps": "twist.linear.x"},
    ("speed", "nav_msgs/msg/Odometry"): {"speed_mps": "twist.twist.linear.x"},
    ("speed", "dbw_mkz_msgs/msg/SteeringReport"): {"speed_mps": "speed"},
    ("steering", "dbw_mkz_msgs/msg/SteeringReport"): {"steering_rad": "steering_wheel_angle"},
    ("accel", "dbw_mkz_msgs/msg/BrakeInfoReport"): {"accel_mps2": "accel_over_ground"},
}
_PLACEHOLDERS = {
    "steering": 'fields = { steering_rad = "FIELD.PATH" }  # road-wheel angle; see options.steering_ratio',
    "accel": 'fields = { accel_mps2 = "FIELD.PATH" }  # else derived from speed',
    "speed": 'fields = { speed_mps = "FIELD.PATH" }',
    "imu": "# sensor_msgs/Imu needs no fields",
    "gnss": "# sensor_msgs/NavSatFix needs no fields",
}


def starter_topic_map(topic_types: dict[str, str], name: str = "my_car") -> str:
    """TOML text of a topic map guessed from topic names and types; review it before use."""
    lines = [
        "# Starter topic map written by `karnet inspect --topic-map`: check every guess, then run",
        "# `karnet ingest rosbag BAGS --topics THIS.toml --out DATASET`.",
        f"name = {json.dumps(name)}",
        "",
        "[options]",
        "steering_ratio = 1.0  # steering-wheel angle / road-wheel angle (14.8 on the Lincoln MKZ)",
        "",
        "[camera]  # required: the first topic present in a drive is used; keep only the front camera(s)",
        f"topics = {_toml_list(_camera_topics(topic_types))}",
    ]
    for stream in STREAM_NAMES:
        lines += ["", *_stream_lines(stream, topic_types)]
    return "\n".join(lines) + "\n"


def _camera_topics(topic_types: dict[str, str]) -> list[str]:
    cameras = [t for t, m in topic_types.items() if m in CAMERA_TYPES]

    def rank(topic: str) -> tuple[int, int, int, str]:
        depth = 1 if "depth" in topic else 0
        front = 0 if any(w in topic for w in ("center", "front")) else 1
        return depth, front, 0 if topic_types[topic] == COMPRESSED_TYPE else 1, topic

    return sorted(cameras, key=rank) or ["/CAMERA/TOPIC"]


def _stream_lines(stream: str, topic_types: dict[str, str]) -> list[str]:
    default_type = {"imu": IMU_TYPE, "gnss": NAVSATFIX_TYPE}.get(stream)
    found: list[tuple[str, dict[str, str]]] = []
    for topic, msgtype in sorted(topic_types.items(), key=lambda kv: _stream_rank(stream, kv[0])):
        if msgtype == default_type:
            found.append((topic, {}))
        elif (stream, msgtype) in _KNOWN_FIELDS:
            found.append((topic, _KNOWN_FIELDS[(stream, msgtype)]))
    if not found:
        need = (
            f"required, as {MANDATORY[stream]}: fill in, or the map is refused"
            if stream in MANDATORY
            else "optional: leave out to derive it from speed"
        )
        return [
            f"# [[{stream}.topics]]  # nothing found; {need}",
            '# topic = "/TOPIC"',
            f"# {_PLACEHOLDERS[stream]}",
        ]
    if stream in MANDATORY:
        lines = [f"[{stream}]  # required: {MANDATORY[stream]}", "required = true  # false is refused"]
    else:
        lines = [f"[{stream}]", "required = false  # a drive without it derives accel from speed"]
    for topic, fields in found:
        lines += ["", f"[[{stream}.topics]]", f"topic = {json.dumps(topic)}  # {topic_types[topic]}"]
        if fields:
            inner = ", ".join(f"{k} = {json.dumps(v)}" for k, v in fields.items())
            lines.append(f"fields = {{ {inner} }}")
    return lines


def _stream_rank(stream: str, topic: str) -> tuple[int, str]:
    """Udacity's preferences first: /fix over /vehicle/gps/fix, twist speed, the vehicle IMU."""
    preferred = {
        "gnss": topic == "/fix",
        "speed": "twist" in topic,
        "imu": topic.startswith("/vehicle/"),
    }.get(stream, False)
    return (0 if preferred else 1), topic


def _toml_list(items: Sequence[str]) -> str:
    return "[\n" + "".join(f"    {json.dumps(i)},\n" for i in items) + "]"
