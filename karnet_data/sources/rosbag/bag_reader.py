"""Reading opened ROS bags: readers, merged messages and a typestore per connection.

`BagSet` holds the open readers of one drive's bags (ROS1 `.bag`, ROS2 folders, `.mcap`, `.db3`),
lists their topics and merges the messages of the chosen connections by receive time. Every
connection is deserialised with a typestore built from its own embedded definition, so bags whose
definitions disagree for one type name are each read with their own; ROS1 definitions are checked
against the connection's MD5. Also here: field paths and header stamps of messages (the latter
also straight from the raw bytes) and `prefetched`, which reads messages ahead on a thread.
"""

from __future__ import annotations

import contextlib
import heapq
import queue
import re
import struct
import threading
from collections.abc import Generator, Iterator, Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, TypeVar

from rosbags.interfaces import Connection, MessageDefinitionFormat
from rosbags.rosbag1 import Reader as Reader1
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from karnet_data.errors import SourceError
from karnet_data.sources.rosbag.bag_index import open_ros1

if TYPE_CHECKING:  # imported when a ROS2 bag is opened: it pulls in mcap, sqlite3 and yaml
    from rosbags.rosbag2 import Reader as Reader2

T = TypeVar("T")


def open_reader(path: Path) -> Reader1 | Reader2:
    """An opened rosbags reader; failures are one-line SourceErrors naming the file and the fix."""
    reader: Reader1 | Reader2
    try:
        if path.suffix == ".bag":
            reader = open_ros1(path)  # the index parsed once per process (bag_index)
        else:
            from rosbags.rosbag2 import Reader as Reader2

            reader = Reader2(path)
            reader.open()
    except Exception as err:  # rosbags raises ReaderError, OSError, ValueError, struct.error ...
        raise SourceError(_open_error(path, err)) from None
    return reader


def _open_error(path: Path, err: Exception) -> str:
    text = _plain(err)
    if "not indexed" in text or "damaged" in text or "Could not read" in text or "Got only" in text:
        fix = f"the recording was interrupted or cut short: `rosbag reindex {path}` (ROS1), or leave it out"
    elif "empty" in text:
        fix = "the file is empty: leave it out"
    else:
        fix = (
            "check that it is a complete ROS1 bag (format 2.0), ROS2 bag folder or MCAP file, or leave it out"
        )
    return f"cannot open bag {path}: {text}; {fix}"


def _plain(err: Exception) -> str:
    """The error's text without the Python tuple repr rosbags puts in some ("damaged: ('...',)")."""
    text = str(err) or type(err).__name__
    text = re.sub(r"""\((['"])(.*?)\1,\)""", r"\2", text)  # ('Header could not be read.',)
    return text.rstrip(". ")  # the caller goes on after a semicolon


class Message(NamedTuple):
    """One message as read (a tuple: made for every message, so kept cheap)."""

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
        if len(streams) == 1:  # one bag: already in receive order, no merge to pay per message
            yield from streams[0]
            return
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

    def reader(self, path: str) -> Reader1 | Reader2:
        return self._readers[path]

    def span(self, path: str, conn: Connection) -> tuple[int, int]:
        """First and last receive time of `conn`'s messages in bag `path`: exact for ROS1 (its index),
        the whole bag's span for ROS2 (rosbags keeps no per-topic times)."""
        reader = self._readers[path]
        entries = reader.indexes.get(conn.id) if isinstance(reader, Reader1) else None
        if entries:
            return min(e.time for e in entries), max(e.time for e in entries)
        return int(reader.start_time), int(reader.end_time)

    def typestore(self, path: str, conn: Connection) -> Typestore:
        """The typestore of `conn`'s own definition (bag `path`), built once per definition."""
        return self._store(path, conn)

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
