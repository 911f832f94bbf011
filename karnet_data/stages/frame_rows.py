"""Shards are written here, from whole columns a row group at a time, and nowhere else.

`Rows` holds what every written frame needs besides its image (computed by `stages.drive` before any
image is touched); `write_frames` pairs the frame pool's images with them, in order, and streams them
into one shard per split (`data/{split}/shard-{index}.parquet`). A shard written whole from a table
(`write_table`: an episode moved to its split once the splits are assigned, `move_to_split`; a format-1
shard divided by split, `build.upgrade`) goes through the same ShardWriter in the same row groups, so
its bytes are those of a streamed write of the same rows.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from karnet_data.errors import SourceError
from karnet_data.format.images import image_value
from karnet_data.format.schema import FRAME_SCHEMA, SPLITS, shard_path
from karnet_data.format.shards import ShardConfig, ShardWriter, column, from_numpy
from karnet_data.records import FloatArray, Int64Array
from karnet_data.stages.align import MISSING_NS
from karnet_data.stages.frame_pool import EncodedFrame
from karnet_data.stages.recipe import IngestConfig
from karnet_data.stages.targets import Targets

Tick = Callable[[int], None]


@dataclass(frozen=True)
class Rows:
    """Per-frame values of the frames that survive alignment and the EKF (images excepted)."""

    t_ns: Int64Array
    split: list[str]
    columns: dict[str, FloatArray]
    classes: np.ndarray
    staleness: dict[str, Int64Array]
    truth: FloatArray | None
    targets: Targets


@dataclass(frozen=True)
class ShardTarget:
    """Where an episode's rows go: one shard per split under the dataset folder `root`."""

    root: Path
    index: int  # the episode's

    def path(self, split: str) -> Path:
        return self.root / shard_path(split, self.index)

    def names(self, split_frames: dict[str, int]) -> tuple[str, ...]:
        """The shards written, relative to the dataset root (data/{split}/shard-…); none without frames."""
        return tuple(shard_path(s, self.index) for s in SPLITS if split_frames.get(s, 0) > 0)


class _Writers:
    """One ShardWriter per shard, opened on its first row; rows gather into row groups, each written
    from whole columns (`_group_columns`) rather than row by row."""

    def __init__(self, drive_id: str, rows: Rows, target: ShardTarget, config: IngestConfig) -> None:
        self._drive_id, self._rows, self._target, self._config = drive_id, rows, target, config
        self._open: dict[str, ShardWriter] = {}
        self._pending: dict[str, list[tuple[int, int, bytes]]] = {}  # (row, frame_index, image)

    def append(self, row: int, frame_index: int, image: bytes) -> None:
        key = self._rows.split[row]
        if key not in self._open:
            self._open[key], self._pending[key] = ShardWriter(self._target.path(key), self._config.shards), []
        pending = self._pending[key]
        pending.append((row, frame_index, image))
        if len(pending) == self._config.shards.row_group_frames:
            self._write(key)

    def _write(self, key: str) -> None:
        group, self._pending[key] = self._pending[key], []
        if group:
            self._open[key].write_group(_group_columns(self._drive_id, group, self._rows))

    def close(self) -> None:
        for key, writer in self._open.items():
            self._write(key)
            writer.close()


def write_frames(
    drive_id: str,
    frames: Iterable[EncodedFrame],
    camera_keep: np.ndarray,
    keep: np.ndarray,
    rows: Rows,
    config: IngestConfig,
    target: ShardTarget,
    tick: Tick,
) -> np.ndarray:
    """Stream frames into the shard(s); returns, per kept row, whether its image decoded."""
    written = np.zeros(len(rows.t_ns), dtype=bool)
    row = 0  # index into rows (frames kept after alignment)
    kept_stamp = 0  # index into camera stamps after the monotonic filter
    frame_index = 0
    pending = 0
    writers = _Writers(drive_id, rows, target, config)
    try:
        for raw_index, frame in enumerate(frames):
            if raw_index >= len(camera_keep) or not camera_keep[raw_index]:
                continue
            survives = bool(keep[kept_stamp])
            kept_stamp += 1
            if not survives:
                continue
            if frame.t_ns != rows.t_ns[row]:
                raise SourceError(f"{drive_id}: frame stamp {frame.t_ns} out of step with the signals")
            if frame.image is not None:
                writers.append(row, frame_index, frame.image)
                written[row] = True
                frame_index += 1
            row += 1
            pending += 1
            if pending == 32:
                tick(pending)
                pending = 0
    finally:
        writers.close()
    tick(pending)
    if row != len(rows.t_ns):
        raise SourceError(f"{drive_id}: the source yielded {row} of {len(rows.t_ns)} expected frames")
    return written


def _group_columns(drive_id: str, group: list[tuple[int, int, bytes]], rows: Rows) -> dict[str, pa.Array]:
    """The columns of a row group of FRAME_SCHEMA: the values of `rows` at the group's rows."""
    at = np.array([row for row, _, _ in group], np.int64)
    n = len(at)
    kinds = {f.name: f.type for f in FRAME_SCHEMA}
    targets = [rows.targets.row(int(k)) for k in at]
    out: dict[str, pa.Array] = {
        "episode_id": column(pa.string(), [drive_id] * n),
        "frame_index": from_numpy(pa.int32(), np.array([i for _, i, _ in group], np.int64)),
        "t_ns": from_numpy(pa.int64(), rows.t_ns[at]),
        "image": column(kinds["image"], [image_value(image) for _, _, image in group]),
        "action_class": from_numpy(pa.int64(), np.asarray(rows.classes)[at]),
        "truth_state": column(kinds["truth_state"], [None] * n)
        if rows.truth is None
        else from_numpy(kinds["truth_state"], rows.truth[at]),
        "split": column(pa.string(), [rows.split[k] for k in at]),
        **{name: column(kinds[name], [t[name] for t in targets]) for name in (targets[0] if targets else {})},
    }
    for name, values in rows.columns.items():
        picked = values[at]
        valid = None if picked.ndim > 1 else ~np.isnan(picked)  # NaN: null (lists keep theirs)
        out[name] = from_numpy(kinds[name], picked, valid)
    for name, stale in rows.staleness.items():
        ages = stale[at]
        out[f"stale_{name}_ns"] = from_numpy(pa.int64(), ages, ages != MISSING_NS)
    return out


def write_table(table: pa.Table, path: Path, config: ShardConfig, schema: pa.Schema = FRAME_SCHEMA) -> None:
    """`table` as the shard `path`, `config.row_group_frames` rows at a time from whole columns.

    `schema`: FRAME_SCHEMA, or the part of it an upgraded dataset has. The table is cast to it: a
    shard read back names its list items `element`, the format `item`.
    """
    table = table.select(schema.names).cast(schema)
    step = config.row_group_frames
    with ShardWriter(path, config, schema) as writer:
        for start in range(0, table.num_rows, step):
            group = table.slice(start, step)
            writer.write_group({name: group[name].combine_chunks() for name in schema.names})


def move_to_split(root: Path, relpath: str, split: str, index: int, config: ShardConfig) -> str:
    """The shard `relpath` of episode `index` written at `split`'s path with its `split` column
    replaced whole (every other column as read), and removed; returns the new path."""
    source = root / relpath
    table = pq.ParquetFile(source).read()  # not pq.read_table: that imports pyarrow.dataset and pandas
    labels = column(pa.string(), [split] * table.num_rows)
    target = shard_path(split, index)
    write_table(
        table.set_column(table.schema.get_field_index("split"), "split", labels), root / target, config
    )
    if target != relpath:
        source.unlink()
    return target
