"""The per-frame image work of a drive (decode, grayscale, square, encode) on a bounded thread pool.

OpenCV releases the GIL in `imdecode`, `resize` and `imencode`, so threads run the frame work on every
core while the main thread does the drive's Python work (alignment, the EKF, the shard writer). A
feeder thread pulls jobs from the source in read order and hands them to the workers; results come
back in that same order, so the output is byte-identical for any thread count. At most
`max_in_flight` frames are queued or being worked on at once, whatever the drive's length: the feeder
waits for the consumer, and memory stays flat.
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol

import cv2
import numpy as np
import numpy.typing as npt

from karnet_data.records import CameraFrame, Drive, ImageArray, Int64Array
from karnet_data.stages.images import ImageConfig, encode, to_square

BoolArray = npt.NDArray[np.bool_]
MAX_IN_FLIGHT = 640  # frames ahead of the shard writer: at most ~50 MB of JPEG + PNG, whatever the drive


@dataclass(frozen=True)
class FrameJob:
    """One camera frame before the image work: its stamp and how to decode it (None: corrupt), and
    its place among the source's camera messages (for `FramePool.want`; -1: not known)."""

    t_ns: int
    decode: Callable[[], ImageArray | None]
    index: int = -1


@dataclass(frozen=True)
class EncodedFrame:
    t_ns: int
    image: bytes | None  # the encoded square frame; None where the frame did not decode


def available_cores() -> int:
    """Cores this process may run on (its affinity mask), not the machine's count."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # no affinity masks (macOS)
        return max(1, os.cpu_count() or 1)


def threads_per_worker(workers: int, cores: int | None = None) -> int:
    """The default `--threads`: the available cores divided among the worker processes, at least 1."""
    return max(1, (cores or available_cores()) // max(1, workers))


class CameraJobs(Protocol):
    """A drive's camera messages handed over before its signals are read (the bag sources): the pool
    starts on them while the signals are read, and `frame_plan` then says which of them are frames."""

    def iter_camera_jobs(self) -> Iterator[FrameJob]:
        """Every camera message as a job, in read order (`FrameJob.index`), needing no camera plan."""
        ...

    def frame_plan(self) -> tuple[BoolArray, Int64Array]:
        """Per camera message in read order, whether it is a frame; and the frames' stamps."""
        ...


class IngestDrive(Drive, Protocol):
    """A drive as `stages.drive.process_drive` runs it: what every source's drives are."""

    def camera_jobs(self) -> CameraJobs | None:
        """Its camera messages before its signals are read, or None: its frames come from `iter_frames`
        once the signals are read."""
        ...

    def input_paths(self) -> tuple[Path, ...]:
        """The files it reads, as this machine names them (for messages; () for a simulator)."""
        ...


def frame_jobs(frames: Iterable[CameraFrame]) -> Iterator[FrameJob]:
    """Decoded frames (a drive's `iter_frames`) as jobs, leaving the square and encode to the pool."""
    for frame in frames:
        yield FrameJob(frame.t_ns, _constant(frame.image))


def _constant(image: ImageArray | None) -> Callable[[], ImageArray | None]:
    return lambda: image


def encode_job(job: FrameJob, config: ImageConfig, wanted: BoolArray | None = None) -> EncodedFrame:
    """The job's frame, squared and encoded; image None where it does not decode, or where `wanted`
    (by `FrameJob.index`) says it will not be written, so it is not decoded at all."""
    if wanted is not None and 0 <= job.index < len(wanted) and not wanted[job.index]:
        return EncodedFrame(job.t_ns, None)
    image = job.decode()
    return EncodedFrame(job.t_ns, None if image is None else encode(to_square(image, config), config))


def planned_frames(
    frames: Iterable[EncodedFrame], keep: BoolArray, t_ns: Int64Array
) -> Iterator[EncodedFrame]:
    """Of the results for every camera message (`CameraJobs.iter_camera_jobs`, in read order), the frames
    that `keep` marks, with their stamps `t_ns` (`CameraJobs.frame_plan`)."""
    stamps = iter(t_ns.tolist())
    for index, frame in enumerate(frames):
        if index >= len(keep):
            return
        if keep[index]:
            yield EncodedFrame(next(stamps), frame.image)


_END = object()


class FramePool:
    """Iterate over the encoded frames of `jobs`, in order; a context manager that stops its threads.

    `threads` 1 still runs the work off the caller's thread (one worker), so reading and encoding
    overlap with the caller the same way at any count.
    """

    def __init__(
        self,
        jobs: Iterator[FrameJob],
        config: ImageConfig,
        *,
        threads: int,
        max_in_flight: int = MAX_IN_FLIGHT,
    ) -> None:
        if threads < 1 or max_in_flight < 1:
            raise ValueError(f"threads and max_in_flight must be >= 1, got {threads} and {max_in_flight}")
        self._jobs, self._config = jobs, config
        self._executor = ThreadPoolExecutor(threads, thread_name_prefix="frame")
        # Each queued future holds its frame; the semaphore bounds queued + running + done-unread.
        self._ahead: queue.Queue[Any] = queue.Queue()
        self._slots = threading.BoundedSemaphore(max_in_flight)
        self._stop = threading.Event()
        self._wanted: BoolArray | None = None
        self._cv2_threads = cv2.getNumThreads()
        cv2.setNumThreads(1)  # our threads are the parallelism: OpenCV's own would oversubscribe
        self._feeder = threading.Thread(target=self._feed, name="frame-feeder", daemon=True)
        self._feeder.start()

    def _feed(self) -> None:
        try:
            for job in self._jobs:
                while not self._slots.acquire(timeout=0.05):
                    if self._stop.is_set():
                        return
                if self._stop.is_set():
                    return
                self._ahead.put(self._executor.submit(self._encode, job))
        except BaseException as err:  # the source's error, raised in the consumer in its place
            self._ahead.put(err)
        finally:
            close = getattr(self._jobs, "close", None)
            if close is not None:
                close()  # a generator's own finally (an open bag) runs here, on the thread that ran it
            self._ahead.put(_END)

    def _encode(self, job: FrameJob) -> EncodedFrame:
        return encode_job(job, self._config, self._wanted)  # the mask as it is when the job starts

    def want(self, wanted: BoolArray) -> None:
        """From now on, skip the image work of jobs whose `FrameJob.index` is False in `wanted` (frames that
        will not be written: dropped by the camera plan or the alignment); they come back with image None."""
        self._wanted = wanted

    def __iter__(self) -> Iterator[EncodedFrame]:
        while (item := self._ahead.get()) is not _END:
            if isinstance(item, BaseException):
                raise item
            future: Future[EncodedFrame] = item
            result = future.result()
            self._slots.release()
            yield result

    def close(self) -> None:
        self._stop.set()
        self._feeder.join()
        with contextlib.suppress(queue.Empty):
            while True:
                item = self._ahead.get_nowait()
                if isinstance(item, Future):
                    item.cancel()
        self._executor.shutdown(wait=True, cancel_futures=True)
        cv2.setNumThreads(self._cv2_threads)

    def __enter__(self) -> FramePool:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, err: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
