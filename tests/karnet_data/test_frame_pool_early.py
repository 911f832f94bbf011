"""The frame pool started before the signals are read: the same shards as the pool started after them,
frames the plan or the alignment drops are never decoded, and a shard moved to its split once the
splits are known holds the bytes of one written there at once."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from karnet_data.format.schema import shard_path
from karnet_data.format.shards import ShardConfig
from karnet_data.sources.rosbag.udacity import UdacitySource
from karnet_data.stages.drive import process_drive
from karnet_data.stages.frame_pool import EncodedFrame, FrameJob, FramePool, planned_frames
from karnet_data.stages.frame_rows import move_to_split
from karnet_data.stages.images import ImageConfig
from karnet_data.stages.recipe import IngestConfig
from karnet_data.stages.splits import PROVISIONAL, TIME_BLOCKS
from tests.karnet_data import bag_factory as bf

CONFIG = ImageConfig(size_px=32)


def files_of(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


class PlannedOnly:
    """A drive without camera jobs: process_drive reads its signals before starting the pool."""

    def __init__(self, drive: Any) -> None:
        self._drive = drive

    def camera_jobs(self) -> None:
        return None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._drive, name)


def test_planned_frames_are_the_kept_messages_with_the_plan_stamps() -> None:
    frames = [EncodedFrame(i, bytes([i])) for i in range(5)]
    keep = np.array([True, False, True, True, False])
    got = list(planned_frames(iter(frames), keep, np.array([10, 20, 30], np.int64)))
    assert got == [EncodedFrame(10, b"\x00"), EncodedFrame(20, b"\x02"), EncodedFrame(30, b"\x03")]
    assert list(planned_frames(iter(frames), keep[:2], np.array([10], np.int64))) == [
        EncodedFrame(10, b"\x00")
    ]


def test_a_frame_that_is_not_wanted_is_never_decoded() -> None:
    decoded: list[int] = []

    def job(i: int) -> FrameJob:
        def decode() -> np.ndarray:
            decoded.append(i)
            return np.full((40, 40), i, np.uint8)

        return FrameJob(i, decode, index=i)

    wanted = threading.Event()

    def source() -> Iterator[FrameJob]:
        yield job(0)  # may start before the mask: decoded
        wanted.wait()
        yield from (job(i) for i in range(1, 6))

    with FramePool(source(), CONFIG, threads=2, max_in_flight=2) as pool:
        pool.want(np.array([False, False, True, False, True, True]))
        wanted.set()
        images = [f.image is not None for f in pool]
    assert images[1:] == [False, True, False, True, True] and sorted(decoded)[-3:] == [2, 4, 5]
    assert 1 not in decoded and 3 not in decoded


@pytest.fixture(scope="module")
def faulty_drive(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """Frames the camera plan drops (zero stamp, duplicate), a corrupt and a truncated frame."""
    folder = tmp_path_factory.mktemp("early") / "drive"
    spec = bf.BagSpec(
        duration_s=4.0,
        texture=12.0,
        corrupt_frames=(30,),
        truncated_frames=(41,),
        duplicate_frames=(50,),
        zero_stamp_frames=(60,),
    )
    bf.write_drive(folder, spec)
    (drive,) = UdacitySource([folder]).drives()
    return drive


@pytest.mark.parametrize("threads", [1, 3])
def test_the_early_pool_writes_the_shards_of_the_planned_pool(
    faulty_drive: Any, tmp_path: Path, threads: int
) -> None:
    summaries = {}
    for name, drive in (("early", faulty_drive), ("planned", PlannedOnly(faulty_drive))):
        summaries[name] = process_drive(
            drive, 0, PROVISIONAL, IngestConfig(), tmp_path / name, lambda n: None, threads=threads
        )
    assert files_of(tmp_path / "early") == files_of(tmp_path / "planned")
    early, planned = summaries["early"], summaries["planned"]
    assert early == planned and early.dropped["corrupt_image"] == 2
    assert early.counts["camera_duplicate"] == 1 and early.frames > 40


def test_a_shard_moved_to_its_split_holds_the_bytes_of_one_written_there(
    faulty_drive: Any, tmp_path: Path
) -> None:
    config = IngestConfig(shards=ShardConfig(row_group_frames=16))  # several row groups
    direct = process_drive(faulty_drive, 3, "validation", config, tmp_path / "direct", lambda n: None)
    written = process_drive(faulty_drive, 3, PROVISIONAL, config, tmp_path / "moved", lambda n: None)
    assert written.shards == (shard_path(PROVISIONAL, 3),)
    moved = move_to_split(tmp_path / "moved", written.shards[0], "validation", 3, config.shards)
    assert (moved,) == direct.shards == (shard_path("validation", 3),)
    assert files_of(tmp_path / "moved") == files_of(tmp_path / "direct")  # the train shard is gone


def test_a_drive_in_time_blocks_writes_a_shard_per_split_at_once(faulty_drive: Any, tmp_path: Path) -> None:
    summary = process_drive(faulty_drive, 3, TIME_BLOCKS, IngestConfig(), tmp_path, lambda n: None)
    splits = ("train", "validation", "test")  # a 4-s drive in time blocks: frames in every split
    assert summary.shards == tuple(shard_path(s, 3) for s in splits)
    assert sorted(files_of(tmp_path)) == sorted(summary.shards)
