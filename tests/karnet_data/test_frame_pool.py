"""The frame pool: frames come back in read order, memory stays bounded, errors and early stops surface,
and a build's files are the same bytes for any --threads and --workers."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from karnet_data.build.pipeline import build_dataset
from karnet_data.sources.rosbag.udacity import UdacitySource
from karnet_data.stages.frame_pool import FrameJob, FramePool, encode_job, threads_per_worker
from karnet_data.stages.images import ImageConfig
from karnet_data.stages.recipe import IngestConfig
from tests.karnet_data import bag_factory as bf

CONFIG = ImageConfig(size_px=32)


def files_of(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def image(i: int) -> np.ndarray:
    return np.random.default_rng(i).integers(0, 256, (48, 64), dtype=np.uint8)


def slow_job(i: int) -> FrameJob:
    def decode() -> np.ndarray:
        time.sleep(0.004 * ((i * 7) % 3))  # later frames often finish first
        return image(i)

    return FrameJob(i, decode)


def test_frames_come_back_in_read_order_with_the_bytes_of_a_serial_encode() -> None:
    jobs = [slow_job(i) for i in range(40)]
    serial = [encode_job(job, CONFIG) for job in jobs]
    with FramePool(iter(jobs), CONFIG, threads=3, max_in_flight=8) as pool:
        assert list(pool) == serial


def test_a_frame_that_does_not_decode_comes_back_as_none_in_its_place() -> None:
    jobs = [FrameJob(0, lambda: image(0)), FrameJob(1, lambda: None), FrameJob(2, lambda: image(2))]
    with FramePool(iter(jobs), CONFIG, threads=2) as pool:
        assert [f.image is None for f in pool] == [False, True, False]


def test_the_pool_reads_at_most_max_in_flight_frames_ahead_of_the_consumer() -> None:
    pulled = 0

    def source() -> Iterator[FrameJob]:
        nonlocal pulled
        for i in range(100):
            pulled += 1
            yield FrameJob(i, lambda i=i: image(i))

    with FramePool(source(), CONFIG, threads=2, max_in_flight=5) as pool:
        for consumed, _frame in enumerate(pool, start=1):
            time.sleep(0.002)  # a slow consumer: the feeder must wait for it
            assert pulled <= consumed + 5 + 1  # + the job the feeder holds while it waits for a slot


def test_an_error_of_the_source_is_raised_in_the_consumer() -> None:
    def source() -> Iterator[FrameJob]:
        yield FrameJob(0, lambda: image(0))
        raise OSError("bag went away")

    with FramePool(source(), CONFIG, threads=2) as pool, pytest.raises(OSError, match="bag went away"):
        list(pool)


def test_an_error_of_a_worker_is_raised_in_the_consumer() -> None:
    jobs = [FrameJob(0, lambda: np.zeros((4, 4, 3), np.uint8))]  # not grayscale
    with FramePool(iter(jobs), CONFIG, threads=2) as pool, pytest.raises(ValueError, match="grayscale"):
        list(pool)


def test_stopping_early_closes_the_source_and_restores_opencv_threads() -> None:
    closed = threading.Event()
    before = cv2.getNumThreads()

    def source() -> Iterator[FrameJob]:
        try:
            for i in range(10_000):
                yield FrameJob(i, lambda i=i: image(i))
        finally:
            closed.set()  # the bag's `with` block

    with FramePool(source(), CONFIG, threads=2, max_in_flight=4) as pool:
        assert cv2.getNumThreads() == 1  # the pool's threads are the parallelism
        next(iter(pool))
    assert closed.is_set() and cv2.getNumThreads() == before


def test_threads_default_to_the_cores_divided_among_the_workers() -> None:
    assert [threads_per_worker(w, cores=2) for w in (1, 2, 3)] == [2, 1, 1]
    assert threads_per_worker(2, cores=16) == 8


def test_a_udacity_build_is_byte_identical_for_any_threads_and_workers(tmp_path: Path) -> None:
    spec = bf.BagSpec(duration_s=2.0, texture=12.0)
    bf.write_drive(tmp_path / "bags" / "a", spec, stem="2016-11-18-10-00-00")
    bf.write_drive(tmp_path / "bags" / "b", spec, stem="2016-11-18-11-00-00")
    source = UdacitySource([tmp_path / "bags"])
    build_dataset(source, IngestConfig(), tmp_path / "t1", workers=1, threads=1)
    build_dataset(source, IngestConfig(), tmp_path / "t3", workers=1, threads=3)
    build_dataset(source, IngestConfig(), tmp_path / "w2", workers=2, threads=2)
    one = files_of(tmp_path / "t1")
    assert len([n for n in one if n.endswith(".parquet")]) >= 2
    assert files_of(tmp_path / "t3") == one
    assert files_of(tmp_path / "w2") == one
