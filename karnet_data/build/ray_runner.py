"""Drives as Ray tasks (`karnet ingest ... --ray`, the optional `ray` extra): the output of the local pool.

Each task runs `process_drive` into a temporary folder on its own node and returns the shard's bytes
through the object store; the driver writes them at the path the drive plan gives (episode order), so
the files, and the version id, are those of `--workers 1` on any cluster: nothing depends on where or
when a task ran. What a cluster needs: karnet and the same library versions on every node (checked: a
task reports its versions) and the bags at the same path on every node (shared storage).

Ray is imported here only, and only when a build asks for it. Ray sets OMP_NUM_THREADS per task; the
frame pool gets its thread count explicitly, equal to the task's CPUs. Nothing here forks (forking in a
Ray worker hangs): the frame pool uses threads.
"""

from __future__ import annotations

import logging
import os
import platform
import shutil
import signal
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from karnet_data.build.destination import scratch_folder
from karnet_data.errors import ConfigError, KarnetError, SourceError
from karnet_data.format.schema import SPLITS, shard_path
from karnet_data.lineage.manifest import library_versions
from karnet_data.stages.drive import EpisodeSummary, process_drive
from karnet_data.stages.frame_pool import IngestDrive, available_cores
from karnet_data.stages.recipe import IngestConfig

log = logging.getLogger(__name__)

INSTALL = 'pip install -e ".[ray]"'
# System failures (a worker killed, say by the OOM killer, a node lost) are retried up to MAX_RETRIES
# times. Of the drive's own errors only OSError is: shared storage has transient ones. A KarnetError or
# a bug fails the same way every time, so a retry would only delay the error; so does a missing or
# unreadable bag, which the task turns into a SourceError (Ray takes only a list of classes here).
MAX_RETRIES = 3
RETRY_EXCEPTIONS: list[type[BaseException]] = [OSError]
LASTING = (FileNotFoundError, PermissionError)
POLL_S = 0.2  # how often the driver looks at finished tasks and the frame counts

Progress = Callable[[str, int], None]


CONNECT_TIMEOUT_S = 30.0  # how long an address may take to answer before the build gives up
CONNECT_POLL_S = 0.25


@dataclass(frozen=True)
class RayCluster:
    """Where `--ray` runs the drives: `address` (host:port, ray://host:port), else RAY_ADDRESS, else a
    local instance of `local_cpus` CPUs (None: the cores available to this process), stopped after.
    An address must accept a connection within `connect_timeout_s` (`ray.init` alone waits for ever
    where nothing listens)."""

    address: str | None = None
    local_cpus: int | None = None
    connect_timeout_s: float = CONNECT_TIMEOUT_S

    def resolved_address(self) -> str | None:
        return self.address or os.environ.get("RAY_ADDRESS") or None


@dataclass(frozen=True)
class TaskResult:
    """What a task sends back: the summary, the files it wrote (the shard; none if no frame survived) by
    their path in the dataset, the frames it ticked, and where and with which library versions it ran."""

    summary: EpisodeSummary
    files: dict[str, bytes]
    frames: int
    versions: dict[str, str]
    node: str


class FrameCounts:
    """A Ray actor: frames written so far per episode. A retried task starts its episode at 0 again, so
    frames count once whatever the retries."""

    def __init__(self) -> None:
        self._frames: dict[int, int] = {}

    def record(self, index: int, frames: int) -> None:
        self._frames[index] = frames

    def snapshot(self) -> dict[int, int]:
        return dict(self._frames)


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError(f"--ray needs the Ray package, which is not installed: {INSTALL}") from None
    return ray


def run_on_ray(
    drives: list[IngestDrive],
    plan: list[str],
    config: IngestConfig,
    tmp: Path,
    threads: int,
    report: Progress,
    cluster: RayCluster,
) -> list[EpisodeSummary]:
    """Every drive as a task of `threads` CPUs; the shards written under `tmp`, summaries in episode order."""
    ray = import_ray()
    with _connected(ray, cluster):
        _check_fits(ray, threads)
        counts = ray.remote(num_cpus=0)(FrameCounts).remote()
        task = ray.remote(drive_task).options(
            num_cpus=threads, max_retries=MAX_RETRIES, retry_exceptions=RETRY_EXCEPTIONS
        )
        pending = {
            task.remote(drive, i, plan[i], config, counts, threads): i for i, drive in enumerate(drives)
        }
        try:
            with _stops_unwrapped():
                return _collect(ray, pending, drives, tmp, counts, report)
        except BaseException:  # a failed drive, SIGTERM or Ctrl-C: stop the others now
            for ref in pending:
                ray.cancel(ref)  # a KeyboardInterrupt in the task: its finally blocks run
            raise
        finally:
            ray.kill(counts)


@contextmanager
def _connected(ray: Any, cluster: RayCluster) -> Iterator[None]:
    """Ray initialised for the block: an existing connection (a notebook's, the tests') is used and kept;
    one made here is closed after (a local instance stops, a cluster is only disconnected from)."""
    if ray.is_initialized():
        yield
        return
    try:
        _init(ray, cluster)
        yield
    finally:
        ray.shutdown()


def _init(ray: Any, cluster: RayCluster) -> None:
    """`ray.init`, keeping the caller's signal handlers: ray.init sets its own for SIGTERM (sys.exit)."""
    address = cluster.resolved_address()
    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    if address:
        wait_for_address(address, cluster.connect_timeout_s)  # in our own code: a stop ends it at once
    try:
        if address:
            ray.init(address=address, logging_level=logging.WARNING)
        else:  # on the loopback address: nothing outside this machine can join or reach it
            ray.init(
                address="local",
                num_cpus=cluster.local_cpus or available_cores(),
                include_dashboard=False,
                logging_level=logging.WARNING,
                _node_ip_address="127.0.0.1",
            )
    except ConnectionError as err:
        raise ConfigError(
            f"cannot reach the Ray cluster at {address} (--ray-address, RAY_ADDRESS): {err}"
        ) from None
    except SystemExit as err:  # Ray's handler took a SIGTERM during ray.init: hand it to the caller's
        if err.code != signal.SIGTERM:
            raise
        _restore(handlers)
        signal.raise_signal(signal.SIGTERM)
        raise
    finally:
        _restore(handlers)


def wait_for_address(address: str, timeout_s: float) -> None:
    """Return once `address` (`host:port`, `ray://host:port`) accepts a TCP connection; a ConfigError
    after `timeout_s` of refusals. `auto` and `local` name no address and pass."""
    endpoint = _endpoint(address)
    if endpoint is None:
        return
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        try:
            with socket.create_connection(endpoint, timeout=max(0.05, min(1.0, left))):
                return
        except OSError as err:
            if time.monotonic() + CONNECT_POLL_S > deadline:
                reason = err.strerror or type(err).__name__
                raise ConfigError(
                    f"cannot reach the Ray cluster at {address} (--ray-address, RAY_ADDRESS): nothing "
                    f"answered at {endpoint[0]}:{endpoint[1]} within {timeout_s:g} s ({reason}); start "
                    "it (`ray start --head`), fix the address, or wait longer with --ray-timeout-s"
                ) from None
        time.sleep(CONNECT_POLL_S)


def _endpoint(address: str) -> tuple[str, int] | None:
    """(host, port) of `host:port` or `ray://host:port`; None for `auto`, `local` or no port."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def _restore(handlers: dict[signal.Signals, Any]) -> None:
    for signum, handler in handlers.items():
        if handler is not None and signal.getsignal(signum) is not handler:
            signal.signal(signum, handler)


@contextmanager
def _stops_unwrapped() -> Iterator[None]:
    """A stop raised by a signal handler inside Ray's blocking calls (ray.wait, ray.get check signals)
    comes out as a SystemError: raise the stop itself, so the caller sees its SIGTERM as without Ray."""
    try:
        yield
    except SystemError as err:
        stop = err.__cause__ or err.__context__
        if stop is not None and not isinstance(stop, Exception):
            raise stop from None
        raise


def _check_fits(ray: Any, threads: int) -> None:
    """A task needing more CPUs than any node has would wait for ever: refuse it now."""
    largest = max((n["Resources"].get("CPU", 0) for n in ray.nodes() if n.get("Alive")), default=0)
    if threads > largest:
        raise ConfigError(
            f"--threads {threads}: each Ray task takes that many CPUs, but the largest node of the "
            f"cluster has {largest:g}; pass --threads {max(1, int(largest))} or fewer"
        )


def drive_task(
    drive: IngestDrive, index: int, plan: str, config: IngestConfig, counts: Any, threads: int
) -> TaskResult:
    """In a Ray worker: one drive into its shards in a temporary folder of this node; their bytes returned."""
    tick = _Ticker(counts, index)
    root = scratch_folder("karnet-ray-")  # laid out as the dataset; a killed worker's goes with the next
    try:
        try:
            summary = process_drive(drive, index, plan, config, root, tick, threads=threads)
        except LASTING as err:  # not retried: every try would fail the same way
            raise SourceError(f"{err} (each Ray node must read the bags at the same path)") from None
        files = {
            p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
        }
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return TaskResult(summary, files, tick.frames, library_versions(), platform.node())


class _Ticker:
    def __init__(self, counts: Any, index: int) -> None:
        self.counts, self.index, self.frames = counts, index, 0

    def __call__(self, n: int) -> None:
        self.frames += n
        self.counts.record.remote(self.index, self.frames)  # fire and forget


def _collect(
    ray: Any, pending: dict[Any, int], drives: list[IngestDrive], tmp: Path, counts: Any, report: Progress
) -> list[EpisodeSummary]:
    """Results as tasks finish, written at once (the object store is freed as refs are dropped);
    frames reported from the live counts, exactly the ticked frames once every task is done."""
    summaries: dict[int, EpisodeSummary] = {}
    done: dict[int, int] = {}  # episode -> frames, of the finished tasks
    versions, reported, moved = library_versions(), 0, 0
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=POLL_S)
        for ref in ready:
            index = pending.pop(ref)
            result = _result(ray, ref, drives[index])
            moved += _write(result, drives[index], versions, tmp, _planned(index))
            summaries[index], done[index] = result.summary, result.frames
        live = ray.get(counts.snapshot.remote())
        total = sum(done.values()) + sum(n for i, n in live.items() if i not in done)
        if total > reported:
            report("frames", total - reported)
            reported = total
        for _ in ready:
            report("episode", 1)
    log.info("ray: %d shard bytes came back for %d frames", moved, reported, extra={"shard_bytes": moved})
    return [summaries[i] for i in range(len(drives))]


def _result(ray: Any, ref: Any, drive: IngestDrive) -> TaskResult:
    """The task's result, or the drive's error: one line for bad input and lost workers."""
    try:
        result: TaskResult = ray.get(ref)
        return result
    except ray.exceptions.RayTaskError as err:
        cause = err.cause
        if isinstance(cause, KarnetError):
            raise type(cause)(f"{_named(drive, str(cause))}: {cause}") from None
        if isinstance(cause, OSError):
            raise SourceError(
                f"{_named(drive, str(cause))}: {cause} (each Ray node must read the bags at the same path: "
                "shared storage)"
            ) from None
        err.add_note(f"while ingesting {_named(drive)} on Ray")
        raise  # a bug: keep the remote traceback
    except ray.exceptions.RayError as err:  # the worker or its node died, retries included
        first = (str(err).strip().splitlines() or [""])[0]
        raise SourceError(
            f"{_named(drive)}: its Ray task failed after up to {MAX_RETRIES} retries "
            f"({type(err).__name__}: {first}); see `ray logs` on the cluster"
        ) from None


def _write(
    result: TaskResult, drive: IngestDrive, versions: dict[str, str], tmp: Path, planned: tuple[str, ...]
) -> int:
    """The task's files written under `tmp`, at the planned shard paths; returns their bytes."""
    if result.versions != versions:
        differ = sorted(
            k for k in versions.keys() | result.versions.keys() if versions.get(k) != result.versions.get(k)
        )
        raise SourceError(
            f"{_named(drive)} ran on Ray node {result.node} with other versions of {', '.join(differ)} than "
            "this machine's, so its shard could differ: install the same versions on every node"
        )
    unplanned = sorted(set(result.files) - set(planned))
    if unplanned:  # the layout is the plan's, never the task's: refuse what the plan did not name
        raise SourceError(f"{_named(drive)}: its Ray task wrote {unplanned}, not only {list(planned)}")
    for relpath, data in result.files.items():
        (tmp / relpath).parent.mkdir(parents=True, exist_ok=True)
        (tmp / relpath).write_bytes(data)
    return sum(len(data) for data in result.files.values())


def _planned(index: int) -> tuple[str, ...]:
    """The shards episode `index` may write: one per split with frames (`stages.drive.process_drive`)."""
    return tuple(shard_path(split, index) for split in SPLITS)


def _named(drive: IngestDrive, message: str = "") -> str:
    """The drive and its bags (paths as this machine names them) unless `message` names one already."""
    bags = [str(path) for path in drive.input_paths()]
    if not bags or any(bag in message for bag in bags):
        return f"drive {drive.drive_id}"
    return f"drive {drive.drive_id} ({', '.join(bags)})"
