"""Stamps of a stream: header stamp or receive time, outliers, zero stamps, order and duplicates.

A stream's stamps are its `header.stamp`s, or the bag receive time when the topic map says so or
every header stamp is zero. Zero header stamps in an otherwise stamped stream are invalid, and so
are stamps more than `max_stamp_offset_s` from the stream's median header-minus-receive offset.
Signal streams then drop rows with NaN and are stable-sorted and de-duplicated; camera frames
stream, so a frame that is not later than every kept frame before it is dropped instead. Every
drop is counted under a name that says why; `nonzero_counts` keeps the counts that happened.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from karnet_data.records import FloatArray, Int64Array, StampSource, Stream
from karnet_data.sources.rosbag.topic_map import REQUIRED_COLUMNS, STREAM_COLUMNS, Clock
from karnet_data.stages.align import sort_and_dedupe

BoolArray = npt.NDArray[np.bool_]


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
    return StampChoice(header_ns, nonzero & ~outlier, StampSource.HEADER, nonzero_counts(counts))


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
    return stream, nonzero_counts({f"{name}_nan_dropped": int(np.count_nonzero(~finite)), **counts})


def nonzero_counts(counts: dict[str, int]) -> dict[str, int]:
    return {k: v for k, v in counts.items() if v}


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
    return CameraPlan(topic, keep, choice.t_ns[keep], choice.source, nonzero_counts(counts))
