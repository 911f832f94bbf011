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

This module holds the drive and the source; the parts they are built from live beside it:
`topic_map` (the map's dataclasses and TOML parsing), `bag_files` (finding bags, grouping them into
drives), `bag_reader` (open bags, merged messages, per-connection typestores), `stamps` (clock
choice, outliers, order, duplicates) and `camera` (frame decoding). Their public names are
re-exported here.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.interfaces import Connection

from karnet_data.errors import ConfigError, SourceError
from karnet_data.records import (
    ACCEL_COLUMNS,
    CameraFrame,
    Drive,
    DriveSignals,
    FloatArray,
    ImageArray,
    Int64Array,
    SourceFile,
    StampSource,
    Stream,
)
from karnet_data.sources.base import register_source
from karnet_data.sources.rosbag.bag_files import (
    ROS2_SUFFIXES,
    BagFile,
    drive_ids,
    find_bag_paths,
    group_drives,
    scan_bag,
)
from karnet_data.sources.rosbag.bag_reader import (
    BagSet,
    Message,
    header_stamp_ns,
    open_reader,
    prefetched,
    raw_header_stamp_ns,
    read_field,
)
from karnet_data.sources.rosbag.camera import (
    CAMERA_TYPES,
    COMPRESSED_TYPE,
    IMAGE_TYPE,
    SUPPORTED_ENCODINGS,
    decode_compressed,
    decode_raw,
)
from karnet_data.sources.rosbag.stamps import (
    CameraPlan,
    StampChoice,
    choose_stamps,
    clean_stream,
    nonzero_counts,
    plan_camera,
    strictly_increasing,
)
from karnet_data.sources.rosbag.topic_map import (
    DEFAULT_FIELDS,
    IMU_TYPE,
    NAVSATFIX_TYPE,
    REQUIRED_COLUMNS,
    STREAM_COLUMNS,
    STREAM_NAMES,
    CameraSpec,
    CameraSwap,
    Clock,
    MapOptions,
    StreamSpec,
    TopicMap,
    TopicSpec,
    load_topic_map,
    parse_topic_map,
    topic_map_to_dict,
)

__all__ = [
    "CAMERA_TYPES",
    "COMPRESSED_TYPE",
    "DEFAULT_FIELDS",
    "IMAGE_TYPE",
    "IMU_TYPE",
    "NAVSATFIX_TYPE",
    "REQUIRED_COLUMNS",
    "ROS2_SUFFIXES",
    "STREAM_COLUMNS",
    "STREAM_NAMES",
    "SUPPORTED_ENCODINGS",
    "BagFile",
    "BagSet",
    "CameraPlan",
    "CameraSpec",
    "CameraSwap",
    "Clock",
    "MapOptions",
    "Message",
    "RosbagDrive",
    "RosbagSource",
    "StampChoice",
    "StreamSpec",
    "TopicMap",
    "TopicSpec",
    "choose_stamps",
    "clean_stream",
    "decode_compressed",
    "decode_raw",
    "drive_ids",
    "find_bag_paths",
    "group_drives",
    "header_stamp_ns",
    "load_topic_map",
    "open_reader",
    "parse_topic_map",
    "plan_camera",
    "prefetched",
    "raw_header_stamp_ns",
    "read_field",
    "scan_bag",
    "smoothed_derivative",
    "source_from_description",
    "strictly_increasing",
    "topic_map_to_dict",
]

log = logging.getLogger(__name__)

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
        return stream, {**choice.counts, **counts, **nonzero_counts(extra)}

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
