"""ROS1 bag indexes read once per process: later opens share it, and see the same messages; a changed
file, a closed sibling reader and concurrent first opens are all handled."""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from rosbags.rosbag1 import Reader as Reader1

from karnet_data.sources.rosbag import bag_index
from karnet_data.sources.rosbag.bag_reader import open_reader
from tests.karnet_data import bag_factory as bf


@pytest.fixture(autouse=True)
def fresh_cache() -> Iterator[None]:
    bag_index.forget()
    yield
    bag_index.forget()


@pytest.fixture
def index_reads(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """One entry per index record rosbags parses."""
    reads: list[int] = []
    parse = Reader1.read_index_data

    def counted(self: Reader1, pos: int, indexes: dict) -> None:  # type: ignore[type-arg]
        reads.append(pos)
        parse(self, pos, indexes)

    monkeypatch.setattr(Reader1, "read_index_data", counted)
    return reads


def messages(path: Path) -> list[tuple[str, int, bytes]]:
    reader = open_reader(path)
    try:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    finally:
        reader.close()


def test_a_second_open_reuses_the_index_and_reads_the_same_messages(
    tmp_path: Path, index_reads: list[int]
) -> None:
    (bag,) = bf.write_drive(tmp_path / "d", bf.BagSpec(duration_s=1.0)).paths
    first = messages(bag)
    parsed = len(index_reads)
    assert parsed > 0
    assert messages(bag) == first
    assert len(index_reads) == parsed  # nothing parsed again


def test_a_rewritten_bag_is_indexed_again(tmp_path: Path, index_reads: list[int]) -> None:
    (bag,) = bf.write_drive(tmp_path / "d", bf.BagSpec(duration_s=1.0)).paths
    before = messages(bag)
    parsed = len(index_reads)
    os.replace(bf.write_drive(tmp_path / "e", bf.BagSpec(duration_s=1.5)).paths[0], bag)
    after = messages(bag)
    assert len(index_reads) > parsed
    assert len(after) > len(before)


def test_closing_one_reader_leaves_another_of_the_same_bag_readable(tmp_path: Path) -> None:
    (bag,) = bf.write_drive(tmp_path / "d", bf.BagSpec(duration_s=1.0)).paths
    expected = messages(bag)
    first, second = open_reader(bag), open_reader(bag)
    first.close()
    try:
        assert [(c.topic, t, bytes(raw)) for c, t, raw in second.messages()] == expected
        assert second.message_count == len(expected)
    finally:
        second.close()


def test_threads_opening_a_bag_at_once_parse_its_index_once(tmp_path: Path, index_reads: list[int]) -> None:
    (bag,) = bf.write_drive(tmp_path / "d", bf.BagSpec(duration_s=1.0)).paths
    results: list[list[tuple[str, int, bytes]]] = []
    threads = [threading.Thread(target=lambda: results.append(messages(bag))) for _ in range(3)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    once = len(index_reads)
    bag_index.forget()
    messages(bag)
    assert len(index_reads) == 2 * once  # three threads parsed it once; after forget() once more
    assert results[0] == results[1] == results[2]


def test_few_indexes_are_kept_and_a_drive_drops_its_own(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    paths = [bf.write_drive(tmp_path / str(i), bf.BagSpec(duration_s=0.5)).paths[0] for i in range(3)]
    monkeypatch.setattr(bag_index, "MAX_BAGS", 2)
    for path in paths:
        messages(path)
    assert [Path(key[0]).parent.name for key in bag_index._indexes] == ["1", "2"]  # the oldest went
    bag_index.forget([str(paths[2])])
    assert [Path(key[0]).parent.name for key in bag_index._indexes] == ["1"]
    monkeypatch.setattr(bag_index, "MAX_ENTRIES", 10)  # fewer messages than one bag has
    bag_index.forget()
    messages(paths[0])
    assert not bag_index._indexes


def test_another_rosbags_release_opens_each_time(
    tmp_path: Path, index_reads: list[int], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(bag_index, "SHARED", False)
    (bag,) = bf.write_drive(tmp_path / "d", bf.BagSpec(duration_s=1.0)).paths
    first = messages(bag)
    once = len(index_reads)
    assert messages(bag) == first and len(index_reads) == 2 * once and not bag_index._indexes
