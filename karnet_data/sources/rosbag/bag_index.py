"""ROS1 bags opened with their index read once per process.

rosbags' `Reader.open` reads every chunk's header and index records: about 0.08 s of CPU for a
60-second Udacity bag (463 chunks, 13,000 messages), and an ingest opens each bag four times (the scan,
the topic check, the frame pass and the signal pass), before and while the frame pool runs. Here the
first open of a file keeps what it read; later opens of the same unchanged file (same size, mtime and
inode) get a fresh file handle with copies of that index. A reader is still one per thread: only the
parsed index is shared, and it is never written after the first open.

Memory: an index costs about 3.4 MB per minute of Udacity drive (rosbags' own, held by any open reader),
so few are kept after their readers close: at most MAX_BAGS bags and MAX_ENTRIES messages, and a
drive drops its bags' once both of its passes have opened them (`forget`).
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path
from typing import Any

from rosbags.rosbag1 import Reader as Reader1

# The index lives in these attributes of rosbags 0.11's Reader (what `_restore` copies, checked by
# tests/karnet_data/test_bag_index.py); another release is opened the ordinary way.
SHARED = version("rosbags").startswith("0.11.")
MAX_BAGS = 8  # a drive's bags are a handful; a scan of a 300-bag set keeps only the last few
MAX_ENTRIES = 600_000  # messages indexed, all kept bags together: ~100 MB, 45 minutes of a Udacity drive


@dataclass(frozen=True)
class _Index:
    connections: list[Any]
    chunk_infos: list[Any]
    chunks: dict[int, Any]
    indexes: dict[int, list[Any]]

    @property
    def entries(self) -> int:
        return sum(len(entries) for entries in self.indexes.values())


_lock = threading.Lock()  # held through a first open, so a second thread waits and reuses it
_indexes: OrderedDict[tuple[str, int, int, int, int], _Index] = OrderedDict()


def open_ros1(path: Path) -> Reader1:
    """An open rosbags ROS1 reader of `path`; the index parsed at most once per unchanged file.

    Errors are rosbags' own (the caller turns them into one-line messages)."""
    reader = Reader1(path)
    if not SHARED:
        reader.open()
        return reader
    try:
        stat = os.stat(path)
    except OSError:
        reader.open()  # rosbags says what is wrong with it
        return reader
    key = (os.path.realpath(path), stat.st_size, stat.st_mtime_ns, stat.st_ino, stat.st_dev)
    with _lock:
        index = _indexes.get(key)
        if index is None:
            reader.open()
            _remember(key, reader)
        else:
            _restore(reader, index)
            _indexes.move_to_end(key)
    return reader


def _remember(key: tuple[str, int, int, int, int], reader: Reader1) -> None:
    if not reader.chunk_infos:  # nothing worth keeping (an empty bag)
        return
    index = _Index(
        list(reader.connections), list(reader.chunk_infos), dict(reader.chunks), dict(reader.indexes)
    )
    if index.entries > MAX_ENTRIES:
        return
    _indexes[key] = index
    while len(_indexes) > MAX_BAGS or sum(i.entries for i in _indexes.values()) > MAX_ENTRIES:
        _indexes.popitem(last=False)


def _restore(reader: Reader1, index: _Index) -> None:
    """Give `reader` its own handle and containers (its `close` clears them) over the shared index."""
    reader.bio = reader.path.open("rb")
    reader.connections = list(index.connections)
    reader.chunk_infos = list(index.chunk_infos)
    reader.chunks = dict(index.chunks)
    reader.indexes = dict(index.indexes)


def forget(paths: list[str] | None = None) -> None:
    """Drop the kept indexes of `paths` (None: all; tests, or a process that rewrites bags in place).
    Open readers keep theirs."""
    wanted = None if paths is None else {os.path.realpath(p) for p in paths}
    with _lock:
        for key in [k for k in _indexes if wanted is None or k[0] in wanted]:
            del _indexes[key]
