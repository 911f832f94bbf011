"""One ROS bag drive: a time-merged set of bags read through a topic map.

`read_signals` reads every selected stream and the camera stamps in one pass over the bags, the
vehicle topics' fields with numpy from the raw bytes (`topic_reader`, `raw_fields`);
`iter_frames` streams the camera frames that the drive's `camera_plan` keeps. The plan (which
camera messages become frames, and their stamps) is a cached property: `read_signals` fills it from
its own pass, so a pipeline reads the camera stamps once; `iter_frames` alone reads them itself.
`camera_jobs` (the drive itself, a `stages.frame_pool.CameraJobs`) hands over every camera message
before any plan, for a frame pool that works while `read_signals` runs (the second, camera-only pass);
`frame_plan` then says which are frames. JPEG bytes are taken from the raw messages
(`camera.compressed_data`) where the definition is the standard one.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Generator, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.interfaces import Connection
from rosbags.rosbag1 import Reader as Reader1

from karnet_data.errors import SourceError
from karnet_data.records import CameraFrame, DriveSignals, ImageArray, Int64Array, SourceFile
from karnet_data.sources.rosbag import bag_index
from karnet_data.sources.rosbag.bag_files import BagFile
from karnet_data.sources.rosbag.bag_reader import BagSet, Message, prefetched, raw_header_stamp_ns
from karnet_data.sources.rosbag.camera import (
    CAMERA_TYPES,
    COMPRESSED_TYPE,
    compressed_data,
    decode_compressed,
    decode_raw,
    standard_compressed,
)
from karnet_data.sources.rosbag.drive_checks import check_no_overlap, check_numeric_fields
from karnet_data.sources.rosbag.samples import Samples
from karnet_data.sources.rosbag.signals import drive_signals
from karnet_data.sources.rosbag.stamps import CameraPlan, plan_camera
from karnet_data.sources.rosbag.topic_map import (
    DEFAULT_FIELDS,
    REQUIRED_COLUMNS,
    STREAM_COLUMNS,
    TopicMap,
    TopicSpec,
)
from karnet_data.sources.rosbag.topic_reader import TopicReader
from karnet_data.stages.frame_pool import CameraJobs, FrameJob

log = logging.getLogger(__name__)

Connections = list[tuple[str, Connection]]  # (bag path, connection) per bag that has the topic


class RosbagDrive:
    """One drive: a time-merged set of bags read through a topic map. Picklable (plain data)."""

    def __init__(self, *, drive_id: str, files: Sequence[BagFile], topic_map: TopicMap) -> None:
        self._drive_id = drive_id
        self.files = tuple(files)
        self.topic_map = topic_map

    @property
    def drive_id(self) -> str:
        return self._drive_id

    def __repr__(self) -> str:
        return f"RosbagDrive({self._drive_id!r}, {len(self.files)} bag(s))"

    def source_files(self) -> list[SourceFile]:
        return [f for bag in self.files for f in bag.files]

    @functools.cached_property
    def camera_plan(self) -> CameraPlan | None:
        """Which camera messages (in read order) become frames, and their stamps; None without a camera.

        Read here from the camera topic alone unless `read_signals` has already set it from its pass.
        """
        with BagSet([f.path for f in self.files]) as bags:
            selection = self._camera_selection(bags.topics(), bags)
            if selection is None:
                return None
            topic, conns = selection
            header, receive = [], []
            for msg in bags.messages(conns):
                header.append(raw_header_stamp_ns(msg.raw, ros1=msg.ros1))
                receive.append(msg.receive_ns)
        return self._plan(topic, header, receive)

    def check_topics(self) -> None:
        """Fail now, before any message is read, if a required topic is missing or unreadable, a field
        of the map names no number, or two bags hold the same topic over the same time.

        Uses only the bags' connection records and index, so a bag without GNSS is refused in a moment
        instead of after a pass over every message; the error names the stream, the bags and the
        topics they hold.
        """
        with BagSet([f.path for f in self.files]) as bags:
            topics = bags.topics()
            camera = self._camera_selection(topics, bags)
            selected = self._stream_selection(topics, bags)
            for name, (spec, conns) in selected.items():
                fields = self._fields(name, spec, conns[0][1])
                check_numeric_fields(self.topic_map.name, name, fields, conns, bags)
            for topic, conns in [
                *([camera] if camera else []),
                *((s.topic, c) for s, c in selected.values()),
            ]:
                check_no_overlap(topic, conns, bags)

    # -- signals -------------------------------------------------------------------------------

    def read_signals(self) -> DriveSignals:
        """Every selected stream in one pass over the bags; also sets `camera_plan` from that pass."""
        with BagSet([f.path for f in self.files]) as bags:
            topics = bags.topics()
            camera = self._camera_selection(topics, bags)
            selected = self._stream_selection(topics, bags)
            samples = {
                name: Samples(spec.topic, conns[0][1].msgtype, self._fields(name, spec, conns[0][1]))
                for name, (spec, conns) in selected.items()
            }
            by_topic: dict[str, list[tuple[str, Samples]]] = {}
            for name, s in samples.items():
                by_topic.setdefault(s.topic, []).append((name, s))
            readers = {topic: TopicReader(targets, bags) for topic, targets in by_topic.items()}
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
                if topic in readers:
                    readers[topic].add(msg)
            for reader in readers.values():
                reader.flush()
        bag_index.forget([f.path for f in self.files])  # the frame pass opened them first (stages.drive)
        plan = self._plan(camera[0], header_ns, receive_ns) if camera is not None else None
        self.camera_plan = plan  # the same plan a camera-only pass finds: iter_frames reuses it
        signals = drive_signals(self.topic_map, plan, self._camera_topics()[1], samples)
        if differing := _differing_definitions(wanted):
            signals.notes["definitions_differ"] = differing
        return signals

    def _plan(self, topic: str, header_ns: list[int], receive_ns: list[int]) -> CameraPlan:
        return plan_camera(
            topic,
            np.array(header_ns, np.int64),
            np.array(receive_ns, np.int64),
            self.topic_map.camera.clock,
            self.topic_map.options.max_stamp_offset_s,
        )

    def _camera_topics(self) -> tuple[tuple[str, ...], str | None]:
        names = {n for f in self.files for n in (Path(f.path).name, Path(f.path).parent.name)}
        return self.topic_map.camera.candidates(sorted(names))

    def _camera_selection(
        self, topics: dict[str, Connections], bags: BagSet
    ) -> tuple[str, Connections] | None:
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
        self, topics: dict[str, Connections], bags: BagSet
    ) -> dict[str, tuple[TopicSpec, Connections]]:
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

    # -- frames --------------------------------------------------------------------------------

    def iter_frames(self) -> Iterator[CameraFrame]:
        """The frames that `camera_plan` keeps, decoded, in read order (None: undecodable)."""
        jobs = self._jobs(prefetch=True)
        try:
            for job in jobs:
                yield CameraFrame(job.t_ns, job.decode())
        finally:
            jobs.close()

    def input_paths(self) -> tuple[Path, ...]:
        """Its bags, as this machine names them."""
        return tuple(Path(bag.path) for bag in self.files)

    def camera_jobs(self) -> CameraJobs:
        """This drive: its camera messages can be handed over before its signals are read."""
        return self

    def iter_camera_jobs(self) -> Iterator[FrameJob]:
        """Every camera message as a job, in read order (`FrameJob.index`), needing no camera plan: the
        frame pool starts on these while `read_signals` reads the rest of the bags, and `frame_plan`
        then says which of them are frames and their stamps. `t_ns` is the raw header stamp."""
        return self._jobs(prefetch=False, planned=False)

    def frame_plan(self) -> tuple[np.ndarray, Int64Array]:
        """Per camera message in read order, whether it is a frame; and the frames' stamps."""
        plan = self.camera_plan
        if plan is None:
            return np.zeros(0, bool), np.zeros(0, np.int64)
        return plan.keep, plan.t_ns

    def _jobs(self, *, prefetch: bool, planned: bool = True) -> Generator[FrameJob, None, None]:
        """Jobs of the plan's frames (`planned`), or of every camera message (their raw header stamps)."""
        plan = self.camera_plan if planned else None
        if planned and plan is None:
            return
        with BagSet([f.path for f in self.files]) as bags:
            if plan is not None:
                conns = bags.topics().get(plan.topic, [])
                for path, conn in conns:  # a bad definition fails here, not as a corrupt frame in a worker
                    bags.check_definition(path, conn)
            elif (selection := self._camera_selection(bags.topics(), bags)) is not None:
                conns = selection[1]
            else:
                return
            raw_limits = {(path, conn.id): _raw_limit(bags, path, conn) for path, conn in conns}
            kept = iter(plan.t_ns) if plan is not None else None
            messages = bags.messages(conns)
            for index, msg in enumerate(prefetched(messages) if prefetch else messages):
                decode = functools.partial(_decode, bags, msg, raw_limits[msg.path, msg.connection.id])
                if plan is None or kept is None:
                    yield FrameJob(raw_header_stamp_ns(msg.raw, ros1=msg.ros1), decode, index)
                elif index >= len(plan.keep):
                    break
                elif plan.keep[index]:
                    yield FrameJob(int(next(kept)), decode, index)


def _raw_limit(bags: BagSet, path: str, conn: Connection) -> int | None:
    """The sequence limit where `conn`'s frames are read from their raw bytes (`compressed_data`)."""
    if conn.msgtype != COMPRESSED_TYPE or not isinstance(bags.reader(path), Reader1):
        return None
    store = bags.typestore(path, conn)
    return int(getattr(store, "max_sequence_length", 2**32)) if standard_compressed(store) else None


def _decode(bags: BagSet, msg: Message, raw_limit: int | None = None) -> ImageArray | None:
    if raw_limit is not None and (data := compressed_data(msg.raw, raw_limit)) is not None:
        return decode_compressed(np.frombuffer(data, np.uint8))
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
