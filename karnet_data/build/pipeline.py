"""Build a dataset: drives through `stages.drive.process_drive` in a process pool, then the meta files.

The output depends only on the sources and the config: episodes are numbered by sorted drive id, each
worker writes whole shards, and everything global (stats, info, card, manifest) is computed afterwards in
episode order. The build happens in a hidden temporary folder renamed into place when complete, so an
interrupted run never leaves a folder that looks like a dataset.
"""

from __future__ import annotations

import logging
import multiprocessing
import queue
import signal
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.context import BaseContext
from multiprocessing.managers import SyncManager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from karnet_data import FORMAT_VERSION
from karnet_data.build.destination import building
from karnet_data.build.episode_cache import EpisodeCache
from karnet_data.build.lifeline import Lifeline, hold
from karnet_data.config import canonical_json, to_dict
from karnet_data.errors import ConfigError, SourceError, writing
from karnet_data.format.metadata import (
    ColumnStats,
    DatasetInfo,
    EpisodeRow,
    Episodes,
    ImageInfo,
    Provenance,
    SplitInfo,
    Stats,
    write_meta,
)
from karnet_data.format.schema import NUM_CLASSES, SPLITS, schema_table
from karnet_data.lineage.commit import write_card_and_manifest
from karnet_data.lineage.manifest import library_versions, recipe_id
from karnet_data.sources.base import Source
from karnet_data.stages.actions import class_table
from karnet_data.stages.drive import EpisodeSummary, assign_splits, describe_drops, process_drive
from karnet_data.stages.frame_pool import IngestDrive, threads_per_worker
from karnet_data.stages.recipe import IngestConfig
from karnet_data.stages.splits import plan_splits, split_method
from karnet_data.stages.stats import Moments, merge_all

if TYPE_CHECKING:
    from karnet_data.build.ray_runner import RayCluster

log = logging.getLogger(__name__)

# progress(kind, n): kind "frames" (n frames written) or "episode" (n episodes finished).
Progress = Callable[[str, int], None]


@dataclass(frozen=True)
class BuildResult:
    path: Path
    version_id: str
    recipe_id: str
    episodes: list[EpisodeSummary]

    @property
    def frames(self) -> int:
        return sum(e.frames for e in self.episodes)


def planned_recipe_id(source: Source, config: IngestConfig) -> str:
    """The recipe id a build of `source` with `config` will record, known before building."""
    return recipe_id(to_dict(config), {"name": source.name, **source.describe()}, library_versions())


def build_dataset(
    source: Source,
    config: IngestConfig,
    out: Path,
    *,
    workers: int = 1,
    threads: int | None = None,
    overwrite: bool = False,
    progress: Progress | None = None,
    inputs: Sequence[Path] = (),
    ray: RayCluster | None = None,
    cache: EpisodeCache | None = None,
) -> BuildResult:
    """Build `source` into `out`; `inputs` are the files and folders read, which `out` must not touch.

    `workers` drives run in parallel processes, each encoding its frames on `threads` threads (default:
    the cores available to this process divided among the workers). Neither enters the recipe: the
    output is byte-identical for any counts.

    `ray`: run the drives as Ray tasks of `threads` CPUs each (default 1) instead (`ray_runner`).

    `cache`: restore the episodes built before from it, and keep the others there (`episode_cache`);
    the output is the same bytes. Not with `ray` (whose tasks write no shard here).

    `out` is checked and claimed, and its temporary folder made, before any drive is read; the commit
    replaces only what the claim found there (`destination`). A full or read-only disk is one line.
    """
    if ray is not None and cache is not None:
        raise ConfigError("an episode cache builds on this machine: leave out --ray or the cache")
    with building(out, overwrite=overwrite, inputs=inputs) as (tmp, claim), writing(out, within=tmp):
        drives = list(source.drives())
        if not drives:
            raise SourceError(f"source {source.name!r} has no drives to ingest")
        ids = [d.drive_id for d in drives]
        if ids != sorted(ids) or len(set(ids)) != len(ids):
            raise SourceError(f"source {source.name!r} must yield unique drives sorted by id, got {ids}")
        train_only = [bool(getattr(d, "train_only", False)) for d in drives]  # DAgger's recorded drives
        plan = plan_splits(ids, config.split, train_only)  # episode splits: once the classes are known
        workers = 1 if len(drives) == 1 else max(1, min(workers, len(drives)))
        threads = threads or (1 if ray is not None else threads_per_worker(workers))
        parallel = (workers, threads)
        if cache is None:
            summaries = _run_episodes(drives, plan, config, tmp, parallel, progress, ray)
        else:
            summaries = _run_cached(drives, plan, config, tmp, parallel, progress, cache)
        summaries = assign_splits(summaries, plan, config, tmp, train_only)  # provisional ones to their split
        kept = [s for s in summaries if s.frames > 0]
        if not kept:
            raise SourceError(
                f"source {source.name!r}: no frame survived alignment ({describe_drops(summaries)}); "
                "see `karnet inspect`"
            )
        for empty in (s for s in summaries if s.frames == 0):  # they wrote no shard
            log.warning("episode %s has no frames after alignment; left out", empty.drive_id)
        described = {"name": source.name, **source.describe()}
        provenance = _provenance(described, config)
        split = sum(s.frames > 0 and not t for s, t in zip(summaries, train_only, strict=True))
        info = _info(kept, config, source=str(described["name"]), recipe_id=provenance.recipe_id, split=split)
        write_meta(tmp, _stats(kept), info, provenance, _episodes(kept))
        manifest = write_card_and_manifest(tmp)  # last: they hash the rest
        claim.commit(tmp)
    return BuildResult(out, manifest.version_id, provenance.recipe_id, kept)


def _run_cached(
    drives: list[IngestDrive],
    plan: list[str],
    config: IngestConfig,
    tmp: Path,
    parallel: tuple[int, int],
    progress: Progress | None,
    cache: EpisodeCache,
) -> list[EpisodeSummary]:
    """`_run_episodes` for the drives `cache` lacks; the others restored from it (before any split moves
    a shard, so an entry holds what the drive itself writes)."""
    report = progress or (lambda kind, n: None)
    keys = [cache.key(drive, i, plan[i], config) for i, drive in enumerate(drives)]
    summaries: dict[int, EpisodeSummary] = {}
    for i, key in enumerate(keys):
        if (restored := cache.restore(key, tmp)) is not None:
            summaries[i] = restored
            report("frames", restored.frames)
            report("episode", 1)
    todo = [i for i in range(len(drives)) if i not in summaries]
    if summaries:
        log.info("episode cache: %d of %d episodes restored", len(summaries), len(drives))
    workers = max(1, min(parallel[0], len(todo)))
    built = _run_episodes(
        [drives[i] for i in todo], [plan[i] for i in todo], config, tmp, (workers, parallel[1]), progress,
        indices=todo,
    )  # fmt: skip
    for i, summary in zip(todo, built, strict=True):
        cache.store(keys[i], summary, tmp)
        summaries[i] = summary
    return [summaries[i] for i in range(len(drives))]


def _run_episodes(
    drives: list[IngestDrive],
    plan: list[str],
    config: IngestConfig,
    tmp: Path,
    parallel: tuple[int, int],  # (worker processes, frame threads per worker)
    progress: Progress | None,
    ray: RayCluster | None = None,
    indices: list[int] | None = None,  # each drive's episode index (default: its place in `drives`)
) -> list[EpisodeSummary]:
    report = progress or (lambda kind, n: None)
    workers, threads = parallel
    indices = list(range(len(drives))) if indices is None else indices
    if ray is not None:
        from karnet_data.build.ray_runner import run_on_ray  # lazy: most builds run without Ray

        return run_on_ray(drives, plan, config, tmp, threads, report, ray)
    if workers <= 1:
        summaries = []
        for index, drive, split in zip(indices, drives, plan, strict=True):
            tick = lambda n: report("frames", n)  # noqa: E731
            summaries.append(process_drive(drive, index, split, config, tmp, tick, threads=threads))
            report("episode", 1)
        return summaries
    return _run_pool(drives, plan, config, tmp, parallel, report, indices)


def _run_pool(
    drives: list[IngestDrive],
    plan: list[str],
    config: IngestConfig,
    tmp: Path,
    parallel: tuple[int, int],
    report: Progress,
    indices: list[int],
) -> list[EpisodeSummary]:
    workers, threads = parallel
    # A forkserver, not fork: simulators and codecs keep process-wide state that must not be shared.
    # Workers fork from a clean server that has imported the libraries once (spawn paid ~3 s each):
    # the stages and the modules of the drives' own classes.
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(_preload(drives))
    with _services(context) as (manager, lifeline):
        pool = ProcessPoolExecutor(
            workers, mp_context=context, initializer=_start_worker, initargs=(lifeline.read,)
        )
        stopped = False
        try:
            ticks: Any = manager.Queue()
            futures: list[Future[EpisodeSummary]] = [
                pool.submit(_worker, drive, index, split, config, tmp, ticks, threads)
                for index, drive, split in zip(indices, drives, plan, strict=True)
            ]
            pending = set(futures)
            while pending:
                _drain(ticks, report)
                for future in [f for f in pending if f.done()]:
                    pending.discard(future)
                    future.result()  # re-raise a worker's error here, in the parent
                    report("episode", 1)
            _drain(ticks, report, timeout_s=0.0)
            return [f.result() for f in futures]  # episode order, never completion order
        except BaseException:
            stopped = True
            _kill_workers(pool)  # an error, SIGTERM or Ctrl-C: stop now, not after the running drives
            raise
        finally:
            # After a kill there is nothing to wait for; waiting could only hang on a dead worker's pipe.
            pool.shutdown(wait=not stopped, cancel_futures=True)


@contextmanager
def _services(context: BaseContext) -> Iterator[tuple[SyncManager, Lifeline]]:
    """The pool's Manager (its queue carries the frame counts) and the lifeline every process started
    for the pool holds, so that all of them die with this one, even after a SIGKILL (lifeline.py)."""
    lifeline = Lifeline(context)
    manager = SyncManager(ctx=context)
    manager.start(hold, (lifeline.read,))  # its server process ignores SIGINT itself
    try:
        yield manager, lifeline
    finally:
        manager.shutdown()
        lifeline.close()


def _preload(drives: list[IngestDrive]) -> list[str]:
    return sorted({process_drive.__module__, *(type(d).__module__ for d in drives)})


def _start_worker(lifeline: Connection) -> None:
    """In a worker: Ctrl-C reaches the whole process group; the parent alone handles it (and kills us);
    and the worker goes when the parent does (`lifeline.hold`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    hold(lifeline)


def _kill_workers(pool: ProcessPoolExecutor) -> None:
    # SIGKILL, since a worker's libraries may handle SIGTERM; its half-written shard lies in the
    # temporary folder, removed next. (Python 3.14 has `pool.kill_workers()`.)
    for process in list(pool._processes.values()):
        process.kill()


def _drain(ticks: Any, report: Progress, timeout_s: float = 0.1) -> None:
    try:
        report("frames", ticks.get(timeout=timeout_s) if timeout_s else ticks.get_nowait())
        while True:
            report("frames", ticks.get_nowait())
    except queue.Empty:
        return


def _worker(
    drive: IngestDrive, index: int, plan: str, config: IngestConfig, root: Path, ticks: Any, threads: int
) -> EpisodeSummary:
    return process_drive(drive, index, plan, config, root, ticks.put, threads=threads)


def _provenance(described: dict[str, Any], config: IngestConfig) -> Provenance:
    versions = library_versions()
    return Provenance(
        format_version=FORMAT_VERSION,
        recipe_id=recipe_id(to_dict(config), described, versions),
        source=described,
        config=to_dict(config),
        versions=versions,
    )


def _stats(episodes: list[EpisodeSummary]) -> Stats:
    """The train split's moments over every episode (the others' are left out at the source)."""
    merged = merge_all([e.moments for e in episodes])
    return Stats(split="train", columns={name: _column(m) for name, m in sorted(merged.items())})


def _column(moments: Moments) -> ColumnStats:
    s = moments.summary()
    return ColumnStats(count=int(s["count"] or 0), mean=s["mean"], std=s["std"], min=s["min"], max=s["max"])


def _info(
    episodes: list[EpisodeSummary], config: IngestConfig, *, source: str, recipe_id: str, split: int
) -> DatasetInfo:
    """info.json's record; `split`: the episodes that took part in the split (not the train-only ones)."""
    histogram = {
        s: tuple(sum(e.class_histogram[s][c] for e in episodes) for c in range(NUM_CLASSES)) for s in SPLITS
    }
    splits = {
        s: SplitInfo(
            episodes=sum(1 for e in episodes if e.split_frames[s] > 0),
            frames=sum(e.split_frames[s] for e in episodes),
        )
        for s in SPLITS
    }
    size, image = config.image.size_px, config.image
    return DatasetInfo(
        format_version=FORMAT_VERSION,
        source=source,
        recipe_id=recipe_id,
        episodes=len(episodes),
        frames=sum(e.frames for e in episodes),
        shards=tuple(shard for e in episodes for shard in e.shards),
        fps=_fps(episodes),
        image=ImageInfo(height=size, width=size, channels=1, codec=image.codec, resize=image.resize),
        schema=schema_table(),
        split_method=split_method(split, config.split),
        splits=splits,
        class_table=class_table(),
        class_histogram=histogram,
        dropped=_sum_counts([e.dropped for e in episodes]),
        null=_sum_counts([e.null for e in episodes]),
        repairs=_sum_counts([e.counts for e in episodes]),
        ekf=_ekf_totals(episodes),
    )


def _fps(episodes: list[EpisodeSummary]) -> float:
    frames = sum(max(e.frames - 1, 0) for e in episodes)
    duration_s = sum((e.t_end_ns - e.t_start_ns) / 1e9 for e in episodes)
    return round(frames / duration_s, 3) if duration_s > 0 else 0.0


def _sum_counts(dicts: list[dict[str, int]]) -> dict[str, int]:
    total: dict[str, int] = {}
    for d in dicts:
        for key, value in d.items():
            total[key] = total.get(key, 0) + int(value)
    return dict(sorted(total.items()))


def _ekf_totals(episodes: list[EpisodeSummary]) -> dict[str, Any]:
    def pooled_rmse(rmses: list[tuple[float | None, int]]) -> float | None:
        pairs = [(rmse, frames) for rmse, frames in rmses if rmse is not None]
        n = sum(frames for _, frames in pairs)
        return (sum(rmse**2 * frames for rmse, frames in pairs) / n) ** 0.5 if n else None

    ekf = [e.ekf for e in episodes]
    return {
        "position_rmse_m": pooled_rmse([(s.position_rmse_m, s.truth_frames) for s in ekf]),
        "speed_rmse_mps": pooled_rmse([(s.speed_rmse_mps, s.truth_frames) for s in ekf]),
        "fixes_used": sum(s.fixes_used for s in ekf),
        "gnss_gaps": sum(s.gnss_gaps for s in ekf),
        "longest_gnss_gap_s": max(s.longest_gnss_gap_s for s in ekf),
        "fix_residual_rms_m": max(s.fix_residual_rms_m for s in ekf),
    }


def _episode_row(e: EpisodeSummary) -> EpisodeRow:
    return EpisodeRow(
        episode_id=e.drive_id,
        episode_index=e.episode_index,
        shards=e.shards,
        frames=e.frames,
        camera_frames=e.camera_frames,
        t_start_ns=e.t_start_ns,
        t_end_ns=e.t_end_ns,
        camera_stamp_source=e.camera_stamp_source,
        split_frames=e.split_frames,
        source_files=tuple(f.name for f in e.source_files),  # own names, never paths (SourceFile)
        source_sha256=tuple(f.sha256 for f in e.source_files),
        dropped=canonical_json(e.dropped).strip(),
        notes=canonical_json(e.notes).strip(),
        ekf_position_rmse_m=e.ekf.position_rmse_m,
        ekf_speed_rmse_mps=e.ekf.speed_rmse_mps,
        ekf_fix_residual_rms_m=e.ekf.fix_residual_rms_m,
        gnss_gaps=e.ekf.gnss_gaps,
        ekf_origin_lat_deg=e.ekf.origin_lat_deg,
        ekf_origin_lon_deg=e.ekf.origin_lon_deg,
        ekf_origin_alt_m=e.ekf.origin_alt_m,
    )


def _episodes(episodes: list[EpisodeSummary]) -> Episodes:
    return Episodes(tuple(_episode_row(e) for e in episodes))
