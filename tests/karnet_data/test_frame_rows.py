"""Row groups built from whole columns hold the bytes of a shard pyarrow writes from the same rows, value
by value: nulls for NaN scalars, stale values and past-the-end targets, lists kept whole, truth present
or not; and a shard written again whole from a table (`write_table`) keeps its bytes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from karnet_data.format.images import image_value
from karnet_data.format.schema import (
    ALIGNED_SIGNALS,
    FRAME_SCHEMA,
    GNSS_FIELDS,
    IMU_FIELDS,
    SPLITS,
    shard_path,
)
from karnet_data.format.shards import ShardConfig
from karnet_data.stages.align import MISSING_NS
from karnet_data.stages.frame_pool import EncodedFrame
from karnet_data.stages.frame_rows import Rows, ShardTarget, write_frames, write_table
from karnet_data.stages.recipe import IngestConfig
from karnet_data.stages.targets import driving_targets


def rows_of(n: int, *, truth: bool, seed: int = 0) -> Rows:
    rng = np.random.default_rng(seed)
    t_ns = np.cumsum(rng.integers(40_000_000, 60_000_000, n)).astype(np.int64)
    state = np.column_stack([np.cumsum(rng.normal(1, 0.1, (n, 2)), axis=0), rng.normal(10, 1, (n, 2))])

    def scalar() -> np.ndarray:
        values = rng.normal(size=n)
        values[rng.random(n) < 0.1] = np.nan
        return values

    columns = {
        name: scalar() for name in ("steering_rad", "accel_mps2", "speed_mps", *IMU_FIELDS, *GNSS_FIELDS)
    }
    for name in ("ekf_corrected", "ekf_predicted", "ego_corrected", "ego_predicted"):
        columns[name] = rng.normal(size=(n, 4))
    columns["ego_predicted"][3, 1] = np.nan  # a NaN inside a list stays in the list
    staleness = {}
    for name in ALIGNED_SIGNALS:
        stale = rng.integers(0, 10**8, n).astype(np.int64)
        stale[rng.random(n) < 0.2] = MISSING_NS
        staleness[name] = stale
    return Rows(
        t_ns=t_ns,
        split=[SPLITS[k] for k in rng.integers(0, 3, n)],
        columns=columns,
        classes=rng.integers(0, 9, n),
        staleness=staleness,
        truth=rng.normal(size=(n, 4)) if truth else None,
        targets=driving_targets(t_ns, state),
    )


def expected_row(frame_index: int, row: int, image: bytes, rows: Rows) -> dict[str, Any]:
    """One frame's shard row, value by value: the oracle for the whole-column groups."""
    out: dict[str, Any] = {
        "episode_id": "ep",
        "frame_index": frame_index,
        "t_ns": int(rows.t_ns[row]),
        "image": image_value(image),
        "action_class": int(rows.classes[row]),
        "truth_state": None if rows.truth is None else rows.truth[row].tolist(),
        "split": rows.split[row],
        **rows.targets.row(row),
    }
    for name, values in rows.columns.items():
        value = values[row]
        out[name] = value.tolist() if np.ndim(value) else (None if np.isnan(value) else float(value))
    for name, stale in rows.staleness.items():
        out[f"stale_{name}_ns"] = None if stale[row] == MISSING_NS else int(stale[row])
    return out


def shards_of(root: Path) -> dict[Path, bytes]:
    return {p.relative_to(root): p.read_bytes() for p in root.rglob("*.parquet")}


@pytest.mark.parametrize("truth", [False, True])
def test_column_groups_write_the_bytes_pyarrow_writes_of_the_rows(tmp_path: Path, truth: bool) -> None:
    n, config = 700, IngestConfig(shards=ShardConfig(row_group_frames=64))
    rows = rows_of(n, truth=truth)
    images = [bytes([k % 251]) * (k % 37) for k in range(n)]
    images[5] = None  # type: ignore[call-overload]  # a frame that does not decode: no row
    frames = [EncodedFrame(int(t), image) for t, image in zip(rows.t_ns, images, strict=True)]
    keep, target = np.ones(n, bool), ShardTarget(tmp_path / "cols", 4)
    written = write_frames("ep", iter(frames), keep, keep, rows, config, target, lambda k: None)
    assert written.sum() == n - 1

    by_split: dict[str, list[dict[str, Any]]] = {}
    for frame_index, row in enumerate(np.flatnonzero(written)):
        by_split.setdefault(rows.split[row], []).append(
            expected_row(frame_index, int(row), images[row], rows)
        )
    for split, expected in by_split.items():
        path = tmp_path / "rows" / shard_path(split, 4)
        path.parent.mkdir(parents=True)
        table = pa.Table.from_pylist(expected, schema=FRAME_SCHEMA)
        pq.write_table(table, path, row_group_size=64, compression="zstd", compression_level=3)
    ours = shards_of(tmp_path / "cols")
    assert len(ours) == 3 and ours == shards_of(tmp_path / "rows")


def test_a_shard_written_again_whole_keeps_its_bytes(tmp_path: Path) -> None:
    config = IngestConfig(shards=ShardConfig(row_group_frames=50))
    rows = rows_of(230, truth=True)
    frames = [EncodedFrame(int(t), bytes([k % 7]) * 9) for k, t in enumerate(rows.t_ns)]
    keep = np.ones(len(frames), bool)
    write_frames("ep", iter(frames), keep, keep, rows, config, ShardTarget(tmp_path / "a", 2), lambda k: None)
    for relpath, data in shards_of(tmp_path / "a").items():
        table = pq.read_table(pa.BufferReader(data))  # as read back: list items named `element`
        write_table(table, tmp_path / "b" / relpath, config.shards)
        assert (tmp_path / "b" / relpath).read_bytes() == data, relpath
