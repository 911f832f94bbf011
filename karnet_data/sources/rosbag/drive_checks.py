"""Checks of a drive's bags that need no message read: the index and the definitions only.

- The same topic twice over the same time. Bags of one folder join one drive while each starts
  within `join_gap_s` of the others' end, which is what recordings split by size or by sensor group
  look like. Two recordings of one stretch of time (two drives, or one drive recorded twice) look
  alike by that rule, but both hold the same topic over the same time, and merged they give one
  episode at twice the camera rate. Such bags are refused, naming both, and never merged: a topic of
  the map held by two bags whose spans of it overlap by more than OVERLAP_TOLERANCE_S. A size split
  holds each message once (no overlap), a sensor-group split each topic once.
- A topic map field that names no number: a boolean (`enabled`) read as a number gives 0 or 1 on
  every message (steering 0 everywhere), a string cannot be read at all. Refused naming the map key.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any

from rosbags.interfaces import Connection
from rosbags.typesys.store import Typestore

from karnet_data.errors import SourceError
from karnet_data.sources.rosbag.bag_reader import BagSet

OVERLAP_TOLERANCE_S = 0.5  # index times of a topic split across bags never overlap; allow rounding
NUMERIC_TYPES = frozenset(
    ("int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64", "float32", "float64",
     "byte", "char")
)  # fmt: skip
_BASE, _NAME, _ARRAY, _SEQUENCE = 1, 2, 3, 4  # rosbags.typesys Nodetype values


def check_no_overlap(topic: str, conns: Sequence[tuple[str, Connection]], bags: BagSet) -> None:
    """Refuse two bags that both hold `topic` over the same time (see the module docstring)."""
    spans: dict[str, tuple[int, int]] = {}
    for path, conn in conns:
        start, end = bags.span(path, conn)
        old = spans.get(path, (start, end))
        spans[path] = (min(old[0], start), max(old[1], end))
    ordered = sorted(spans.items(), key=lambda item: item[1])
    for (first, (_, end_a)), (second, (start_b, end_b)) in itertools.pairwise(ordered):
        overlap_s = (min(end_a, end_b) - start_b) / 1e9
        if overlap_s > OVERLAP_TOLERANCE_S:
            raise SourceError(
                f"bags {first} and {second} both hold {topic} over the same {overlap_s:.1f} s (from "
                f"{_utc(start_b)} UTC): two recordings of one time, not parts of one drive; put them in "
                "separate folders (each folder gives its own drives) or leave one out"
            )


def _utc(t_ns: int) -> str:
    return datetime.fromtimestamp(t_ns / 1e9, tz=UTC).strftime("%Y-%m-%d %H:%M:%S")


def check_numeric_fields(
    map_name: str, stream: str, fields: dict[str, str], conns: Sequence[tuple[str, Connection]], bags: BagSet
) -> None:
    """Refuse a field path of the map that names a boolean or string field of a connection's type."""
    seen: set[tuple[str, str, str]] = set()
    for path, conn in conns:
        key = (conn.msgtype, conn.msgdef.data, conn.digest)
        if key in seen:
            continue
        seen.add(key)
        store = bags.typestore(path, conn)
        for column, field in fields.items():
            kind = _field_type(store, conn.msgtype, field)
            if kind is not None and kind not in NUMERIC_TYPES:
                raise SourceError(
                    f"topic map {map_name!r}: {stream}.topics.fields.{column} = {field!r} is a {kind} field "
                    f"of {conn.msgtype} (bag {path}, topic {conn.topic}), not a number: name a numeric field "
                    "(`karnet inspect BAG` lists each type's definition)"
                )


def _field_type(store: Typestore, msgtype: str, path: str) -> str | None:
    """The base type (`float64`, `bool`, `string`; a message type where the path ends at one) of `path`
    in `msgtype`; None where the definition cannot say (a field it lacks is refused when read)."""
    current = msgtype
    for part in path.split("."):
        name, _, index = part.partition("[")
        try:
            fields: dict[str, Any] = dict(store.get_msgdef(current).fields)
        except KeyError:  # a type the store lacks: the read names the problem
            return None
        if name not in fields:
            return None
        kind, detail = int(fields[name][0]), fields[name][1]
        if index and kind in (_ARRAY, _SEQUENCE):
            kind, detail = int(detail[0][0]), detail[0][1]  # the item's node
        if kind == _NAME:
            current = str(detail)
        elif kind == _BASE:
            return str(detail[0])
        else:
            return None  # an array or sequence without an index: not one value
    return current
