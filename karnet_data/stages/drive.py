"""One drive through every stage into its shard(s): the unit of work a worker process runs.

Order matters for time and memory: the frame pool starts first (for drives that can hand over their
camera messages before the signals are read, `frame_pool.CameraJobs`), decoding and encoding on the
other cores while this thread reads the small signals, aligns and filters them; the rows of the frames
that survive are then known, and the encoded images stream from the pool (at most
`frame_pool.MAX_IN_FLIGHT` ahead) straight into the shard writer (`frame_rows`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from karnet_data.errors import SourceError
from karnet_data.format.schema import (
    ALIGNED_SIGNALS,
    GNSS_FIELDS,
    IMU_FIELDS,
    NUM_CLASSES,
    SPLITS,
    STATS_COLUMNS,
)
from karnet_data.records import Drive, DriveSignals, FloatArray, Int64Array, SourceFile, Stream
from karnet_data.stages import geo
from karnet_data.stages.actions import discretise
from karnet_data.stages.align import AlignResult, align_drive, monotonic_keep, sort_and_dedupe
from karnet_data.stages.ego import frame_period_s
from karnet_data.stages.ekf import EkfResult, EkfSummary, check_sensors, gyro_reads_zero, summarise
from karnet_data.stages.frame_pool import EncodedFrame, FramePool, IngestDrive, frame_jobs, planned_frames
from karnet_data.stages.frame_rows import Rows, ShardTarget, move_to_split, write_frames
from karnet_data.stages.observe import DriveStates, observe_drive
from karnet_data.stages.plausible import plausible_fixes
from karnet_data.stages.recipe import IngestConfig
from karnet_data.stages.splits import PROVISIONAL, TIME_BLOCKS, assign_episodes, time_block_splits
from karnet_data.stages.stats import Moments, column_moments
from karnet_data.stages.targets import EXPERT_PLAN_STREAM, LANE_CHANGE_STREAM, driving_targets

log = logging.getLogger(__name__)
Tick = Callable[[int], None]


@dataclass(frozen=True)
class EpisodeSummary:
    """What the meta files and the card need of one episode; small and picklable."""

    drive_id: str
    episode_index: int
    shards: tuple[str, ...]  # relative paths, one per split with frames (none without frames)
    frames: int
    camera_frames: int
    t_start_ns: int
    t_end_ns: int
    camera_stamp_source: str
    split_frames: dict[str, int]
    class_histogram: dict[str, list[int]]
    dropped: dict[str, int]
    null: dict[str, int]
    counts: dict[str, int]
    notes: dict[str, str]
    ekf: EkfSummary
    source_files: list[SourceFile] = field(default_factory=list)
    moments: dict[str, Moments] = field(default_factory=dict)


def describe_drops(summaries: list[EpisodeSummary]) -> str:
    """Frames dropped per reason over the episodes, largest first: what `no frame survived` prints.

    A frame may count under several reasons (steering and speed both stale, say).
    """
    camera = sum(s.camera_frames for s in summaries)
    total: dict[str, int] = {}
    for summary in summaries:
        for reason, n in summary.dropped.items():
            total[reason] = total.get(reason, 0) + n
    reasons = sorted(((n, r) for r, n in total.items() if n), key=lambda nr: (-nr[0], nr[1]))
    listed = ", ".join(f"{r} {n}" for n, r in reasons) or "none"
    return f"{camera} camera frame(s); dropped because of: {listed}"


def process_drive(
    drive: IngestDrive,
    episode_index: int,
    split_plan: str,
    config: IngestConfig,
    root: Path,
    tick: Tick,
    *,
    threads: int = 1,
) -> EpisodeSummary:
    """The drive's frames into one shard per split under the dataset folder `root`
    (`data/{split}/shard-{episode_index}.parquet`; the summary names them).

    `threads`: the frame pool's (a runtime setting: the shards' bytes are the same for any count).

    A drive that can hand over its camera messages before its signals are read (`camera_jobs`, the
    bag sources) gets its frame pool started first, so the frames are decoded and encoded on the
    other cores while this thread reads the signals and runs the EKF and the alignment; the camera plan
    then picks the frames among them (`frame_pool.planned_frames`) and the frames no row needs are
    skipped (`FramePool.want`). Otherwise the pool starts once the signals are read. Either way it
    works at most `frame_pool.MAX_IN_FLIGHT` frames ahead of the shard writer.
    """
    target = ShardTarget(root, episode_index)
    jobs = drive.camera_jobs()
    if jobs is None:
        signals = drive.read_signals()
        with FramePool(frame_jobs(drive.iter_frames()), config.image, threads=threads) as pool:
            return _process(
                drive, signals, pool, lambda _: None, split_plan, config, target, tick, episode_index
            )
    with FramePool(jobs.iter_camera_jobs(), config.image, threads=threads) as pool:
        signals = drive.read_signals()
        keep, t_ns = jobs.frame_plan()
        pool.want(keep)
        messages = np.flatnonzero(keep)  # camera message of each planned frame

        def want(frames: np.ndarray) -> None:
            wanted = np.zeros(len(keep), bool)
            wanted[messages[frames]] = True
            pool.want(wanted)

        frames = planned_frames(pool, keep, t_ns)
        return _process(drive, signals, frames, want, split_plan, config, target, tick, episode_index)


def _process(
    drive: Drive,
    signals: DriveSignals,
    frames: Iterable[EncodedFrame],
    want: Callable[[np.ndarray], None],
    split_plan: str,
    config: IngestConfig,
    target: ShardTarget,
    tick: Tick,
    episode_index: int,
) -> EpisodeSummary:
    camera_keep = monotonic_keep(signals.camera_t_ns)
    camera_t = signals.camera_t_ns[camera_keep]
    streams, counts = _clean_streams(signals)
    counts["camera_nonmonotonic_or_duplicate"] = int(np.count_nonzero(~camera_keep))
    observed = _observe(drive.drive_id, streams, camera_t, config)
    ekf = observed.ekf
    aligned = align_drive(camera_t, streams, config.align)
    ekf_ok = ~np.isnan(ekf.corrected).any(axis=1) & ~np.isnan(ekf.predicted).any(axis=1)
    keep = aligned.keep & ekf_ok
    dropped = dict(aligned.dropped)
    dropped["ekf_not_initialised"] = int(np.count_nonzero(aligned.keep & ~ekf_ok))
    span = (int(camera_t[0]), int(camera_t[-1])) if len(camera_t) else (0, 0)
    rows = _rows(camera_t, keep, aligned, observed, signals, split_plan, span, config)
    written_frames = np.zeros(len(signals.camera_t_ns), bool)  # per planned frame: is it written?
    written_frames[np.flatnonzero(camera_keep)[keep]] = True
    want(written_frames)
    written = write_frames(drive.drive_id, frames, camera_keep, keep, rows, config, target, tick)
    dropped["corrupt_image"] = int(np.count_nonzero(~written))
    return _summarise(
        drive, episode_index, signals, camera_t, rows, written, ekf, aligned, dropped, counts, target
    )


def _clean_streams(signals: DriveSignals) -> tuple[dict[str, Stream], dict[str, int]]:
    """Every stream sorted and de-duplicated, the GNSS fixes no car could have made dropped (for every
    source: a bag's were already checked as they were read, so this finds nothing more there)."""
    streams: dict[str, Stream] = {}
    counts = dict(signals.counts)
    for name, stream in sorted(signals.streams.items()):
        clean, repairs = sort_and_dedupe(stream)
        if name == "gnss":
            clean, dropped = plausible_fixes(clean)
            repairs = {**repairs, **dropped}
        streams[name] = clean
        for key, value in repairs.items():
            counts[key] = counts.get(key, 0) + value
    return streams, counts


def _observe(
    drive_id: str, streams: dict[str, Stream], camera_t: Int64Array, config: IngestConfig
) -> DriveStates:
    """Every camera frame's state from the samples at or before it (stages.observe), over all frames so
    that a frame dropped by alignment still serves as its neighbour's previous state."""
    check_sensors(streams.get("imu"), streams.get("gnss"), drive_id=drive_id)
    if len(camera_t) == 0:
        raise SourceError(f"{drive_id}: no camera frames; check the camera topic with `karnet inspect`")
    imu = streams["imu"]
    return observe_drive(
        imu,
        streams["gnss"],
        camera_t,
        config.ekf,
        speed=streams.get("speed"),
        gyro_usable=config.ekf.attitude == "gyro" and not gyro_reads_zero(imu),
        period_s=frame_period_s(camera_t),
    )


def _rows(
    camera_t: Int64Array,
    keep: np.ndarray,
    aligned: AlignResult,
    observed: DriveStates,
    signals: DriveSignals,
    split_plan: str,
    span: tuple[int, int],
    config: IngestConfig,
) -> Rows:
    t = camera_t[keep]
    ekf = observed.ekf
    steering = aligned.signals["steering"].values[keep, 0]
    accel = aligned.signals["accel"].values[keep, 0]
    imu = aligned.signals["imu"].values[keep, :6]
    gnss = aligned.signals["gnss"].values[keep, :3]
    columns: dict[str, FloatArray] = {
        "steering_rad": steering,
        "accel_mps2": accel,
        "speed_mps": aligned.signals["speed"].values[keep, 0],
        **{name: imu[:, i] for i, name in enumerate(IMU_FIELDS)},
        **{name: gnss[:, i] for i, name in enumerate(GNSS_FIELDS)},
        "ekf_corrected": ekf.corrected[keep],
        "ekf_predicted": ekf.predicted[keep],
        "ego_corrected": observed.ego_corrected[keep],
        "ego_predicted": observed.ego_predicted[keep],
    }
    split = time_block_splits(t, span, config.split) if split_plan == TIME_BLOCKS else [split_plan] * len(t)
    staleness = {name: aligned.signals[name].staleness_ns[keep] for name in ALIGNED_SIGNALS}
    return Rows(
        t,
        split,
        columns,
        discretise(steering, accel, config.actions),
        staleness,
        _truth(t, signals, ekf),
        driving_targets(
            t,
            ekf.corrected[keep],
            signals.streams.get(LANE_CHANGE_STREAM),
            signals.streams.get(EXPERT_PLAN_STREAM),
        ),
    )


def _truth(t: Int64Array, signals: DriveSignals, ekf: EkfResult) -> FloatArray | None:
    """Simulator truth at the frame stamps, moved into the EKF's ENU frame (origin: first fix)."""
    if signals.truth is None or signals.truth_origin_lla is None:
        return None
    truth = signals.truth
    idx = np.clip(np.searchsorted(truth.t_ns, t), 0, len(truth) - 1)
    if not np.array_equal(truth.t_ns[idx], t):
        raise SourceError("simulator truth must be sampled at every camera stamp")
    values = truth.values[idx].copy()
    enu = np.column_stack([values[:, 0], values[:, 1], np.zeros(len(t))])
    lla = geo.enu_to_geodetic(enu, signals.truth_origin_lla)
    moved = geo.geodetic_to_enu(lla[:, 0], lla[:, 1], lla[:, 2], ekf.origin_lla)
    values[:, :2] = moved[:, :2]  # the frames' axes differ by < 1e-4 rad over a drive: velocities kept
    return values


def _summarise(
    drive: Drive,
    episode_index: int,
    signals: DriveSignals,
    camera_t: Int64Array,
    rows: Rows,
    written: np.ndarray,
    ekf: EkfResult,
    aligned: AlignResult,
    dropped: dict[str, int],
    counts: dict[str, int],
    target: ShardTarget,
) -> EpisodeSummary:
    split = np.asarray(rows.split)[written]
    classes = rows.classes[written]
    histogram = {s: np.bincount(classes[split == s], minlength=NUM_CLASSES).tolist() for s in SPLITS}
    train = written & (np.asarray(rows.split) == "train")
    moments = column_moments({name: rows.columns[name][train] for name in STATS_COLUMNS})
    t_written = rows.t_ns[written]
    split_frames = {s: int(np.count_nonzero(split == s)) for s in SPLITS}
    return EpisodeSummary(
        drive_id=drive.drive_id,
        episode_index=episode_index,
        shards=target.names(split_frames),
        frames=int(np.count_nonzero(written)),
        camera_frames=len(signals.camera_t_ns),
        t_start_ns=int(t_written[0]) if len(t_written) else 0,
        t_end_ns=int(t_written[-1]) if len(t_written) else 0,
        camera_stamp_source=str(signals.camera_stamp_source),
        split_frames=split_frames,
        class_histogram=histogram,
        dropped=dropped,
        null=dict(aligned.null),
        counts=counts,
        notes=dict(signals.notes),
        ekf=_ekf_summary(ekf, rows, written),
        source_files=list(drive.source_files()),
        moments=moments,
    )


def _ekf_summary(ekf: EkfResult, rows: Rows, written: np.ndarray) -> EkfSummary:
    truth = None if rows.truth is None else rows.truth[written]
    return summarise(ekf, rows.columns["ekf_corrected"][written], truth)


def assign_splits(
    summaries: list[EpisodeSummary],
    plan: list[str],
    config: IngestConfig,
    root: Path,
    train_only: Sequence[bool] = (),
) -> list[EpisodeSummary]:
    """The episode splits, once every episode's classes are known (`splits.assign_episodes`).

    Episodes planned PROVISIONAL were written as train; the shard of each that goes to validation or
    test is written at its split's path with the split column replaced (`frame_rows.move_to_split`:
    the bytes of a direct write, a shard's bytes depending only on its rows), and its summary follows.
    Episodes without frames take no part, nor `train_only` ones (they stay train: `splits.plan_splits`);
    a time-block plan passes through unchanged.
    """
    only = list(train_only) or [False] * len(summaries)
    if any(p != PROVISIONAL for p in plan):
        return summaries
    kept = [i for i, s in enumerate(summaries) if s.frames > 0 and not only[i]]
    names = assign_episodes([summaries[i].class_histogram[PROVISIONAL] for i in kept], config.split)
    out = list(summaries)
    for i, name in zip(kept, names, strict=True):
        if name != PROVISIONAL:
            summary = summaries[i]
            shard = move_to_split(root, summary.shards[0], name, summary.episode_index, config.shards)
            out[i] = _moved(summary, name, shard)
    return out


def _moved(summary: EpisodeSummary, split: str, shard: str) -> EpisodeSummary:
    histogram = summary.class_histogram[PROVISIONAL]
    return replace(
        summary,
        shards=(shard,),
        split_frames={s: summary.frames if s == split else 0 for s in SPLITS},
        class_histogram={s: list(histogram) if s == split else [0] * NUM_CLASSES for s in SPLITS},
        moments={},  # stats.json holds the train split only
    )
