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

This module holds the source ("rosbag" in `sources.registry`); the parts it is built from live beside
it: `drive` (one drive: one pass for the signals, the camera plan, the frames), `topic_reader` and
`raw_fields` (a topic's fields read with numpy from the raw ROS1 bytes, rosbags deserialising what they
cannot read), `samples` (per-message field extraction), `signals` (samples to `DriveSignals`: stamps, conversions, derived accel),
`topic_map` (the map's dataclasses and TOML parsing), `bag_files` (finding bags, grouping them into
drives), `bag_reader` (open bags, merged messages, per-connection typestores), `stamps` (clock
choice, outliers, order, duplicates) and `camera` (frame decoding). Import each name from its module.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from karnet_data.errors import ConfigError, SourceError
from karnet_data.sources.rosbag.bag_files import BagFile, drive_ids, find_bag_paths, group_drives, scan_bag
from karnet_data.sources.rosbag.drive import RosbagDrive
from karnet_data.sources.rosbag.topic_map import TopicMap, parse_topic_map, topic_map_to_dict
from karnet_data.stages.frame_pool import IngestDrive

log = logging.getLogger(__name__)


class RosbagSource:
    """Bags (files or folders) read through a topic map; one drive per folder and time group."""

    name = "rosbag"

    def __init__(
        self,
        inputs: Sequence[Path | str],
        topic_map: TopicMap,
        *,
        join_gap_s: float = 5.0,
        recorded_drives: Mapping[str, Sequence[Path]] | None = None,
        expected_sha256: dict[str, str] | None = None,
    ) -> None:
        """`recorded_drives` ({drive id: bag paths}, from a rebuild) replaces the grouping by folder and
        time, so a rebuild gives the recorded drives however the bags are laid out now;
        `expected_sha256` ({sha256: file name}) are the recorded files, each of which must be read."""
        if not (join_gap_s >= 0 and math.isfinite(join_gap_s)):  # inf once overflowed when grouping
            raise ConfigError(f"join_gap_s must be a finite number >= 0, got {join_gap_s}")
        self.inputs = [Path(p) for p in inputs]
        self.topic_map = topic_map
        self.join_gap_s = float(join_gap_s)
        self._recorded = recorded_drives
        self._expected = expected_sha256
        self._drives: list[RosbagDrive] | None = None

    def drives(self) -> list[IngestDrive]:
        return list(self._scan())

    def describe(self) -> dict[str, Any]:
        """Files by own name, sha256, size and drive: no path, so where the bags lie never counts."""
        files = [
            {"drive": d.drive_id, "name": f.name, "sha256": f.sha256, "size": f.size}
            for d in self._scan()
            for f in d.source_files()
        ]
        return {
            "files": sorted(files, key=lambda f: (f["drive"], f["name"], f["sha256"])),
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
        if self._recorded is not None:
            ids, groups = _recorded_groups(bags, self._recorded)
        else:
            groups = group_drives(bags, self.join_gap_s)
            ids = drive_ids(groups)
        drives = [
            RosbagDrive(drive_id=i, files=g, topic_map=self.topic_map)
            for i, g in zip(ids, groups, strict=True)
        ]
        for drive in drives:
            drive.check_topics()  # a missing required topic fails here, not after reading the bags
        return sorted(drives, key=lambda d: d.drive_id)

    def _check_expected(self, bags: Iterable[BagFile]) -> None:
        if self._expected is None:
            return
        have = {f.sha256 for b in bags for f in b.files}
        for sha, name in sorted(self._expected.items(), key=lambda item: item[1]):
            if sha not in have:
                raise SourceError(
                    f"recorded source file {name} (sha256 {sha[:12]}) is not among the bags read (changed or "
                    "missing); restore it to rebuild"
                )


def _recorded_groups(
    bags: list[BagFile], recorded: Mapping[str, Sequence[Path]]
) -> tuple[list[str], list[list[BagFile]]]:
    """The recorded drives (ids and bags) of a rebuild; bags left out as empty stay out."""
    by_path = {Path(b.path).resolve(): b for b in bags}
    ids = sorted(recorded)
    groups = [
        sorted(
            (by_path[p.resolve()] for p in recorded[i] if p.resolve() in by_path),
            key=lambda b: (b.start_ns, b.name),
        )
        for i in ids
    ]
    return ids, groups


def bag_inputs(described: dict[str, Any], located: Mapping[str, Path]) -> dict[str, list[Path]]:
    """{drive id: bag paths} from the recorded files and where a rebuild found each (by sha256).

    A recorded name `FOLDER/FILE` lies inside a ROS2 bag folder: the bag is that folder.
    """
    drives: dict[str, list[Path]] = {}
    for f in described["files"]:
        path = located[str(f["sha256"])]
        bag = path.parents[len(Path(str(f["name"])).parts) - 2] if "/" in str(f["name"]) else path
        if bag not in drives.setdefault(str(f["drive"]), []):
            drives[str(f["drive"])].append(bag)
    return drives


def expected_files(described: dict[str, Any]) -> dict[str, str]:
    return {str(f["sha256"]): str(f["name"]) for f in described["files"]}


def source_from_description(described: dict[str, Any], located: Mapping[str, Path]) -> RosbagSource:
    """Rebuild a RosbagSource from its `describe()` output and the files a rebuild found (its factory in
    `sources.registry`)."""
    drives = bag_inputs(described, located)
    return RosbagSource(
        [p for paths in drives.values() for p in paths],
        # partial: a recorded map is rebuilt as it was, even if today's checks would refuse it
        parse_topic_map(described["topic_map"], "recorded topic map", partial=True),
        join_gap_s=float(described["join_gap_s"]),
        recorded_drives=drives,
        expected_sha256=expected_files(described),
    )
