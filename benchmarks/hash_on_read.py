"""What integrity on read costs a training epoch of the window loader.

    python benchmarks/hash_on_read.py --data /tmp/hw_bench     # a dataset from `karnet ingest highway`

One "epoch" is what training does before and during its first epoch: open the dataset, build the frame
index, and read every train window once through the training DataLoader (shuffled row-group batches,
PNG decoding). Two ways, interleaved `--repeats` times in the same run (the first round is a warm-up, so
both read from the page cache):
- verified: today's path. `open_dataset` checks the manifest (sizes, symlinks, meta files hashed) and
  the index reads each shard whole once, hashes it and parses the small columns from memory;
- unverified: the path before integrity checks, for comparison. No check at open, and the index reads
  only the small columns from disk (`pq.ParquetFile.read(columns=...)`).
Prints a Markdown block for benchmarks/RESULTS.md (medians, and verified / unverified ratios).
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import os
import platform
import statistics
import time
from pathlib import Path
from unittest import mock

import pyarrow.parquet as pq
import torch
from bench_env import load_average

from karnet_data.format.dataset import Dataset, open_dataset
from karnet_data.format.integrity import Shard
from karnet_models.training.loop import loader
from karnet_models.windows import (
    INDEX_COLUMNS,
    FrameIndex,
    Normaliser,
    StateForm,
    WindowBatches,
    WindowDataset,
)

Times = dict[str, float]


def unverified_read(ds: Dataset, relpath: str, columns: object = None) -> Shard:
    """The index's read before integrity checks: only the small columns, from disk, no hash."""
    path = ds.root / relpath
    parquet = pq.ParquetFile(path)
    meta = parquet.metadata
    table = parquet.read(columns=[*INDEX_COLUMNS, *StateForm.PAPER.columns])
    groups = tuple(meta.row_group(g).num_rows for g in range(meta.num_row_groups))
    return Shard(path, table, groups, tuple(parquet.schema_arrow.names))


def epoch(data: Path, verified: bool, window: int, batch: int, workers: int) -> Times:
    """Seconds to open, index and read one train epoch."""
    start = time.perf_counter()
    ds = open_dataset(data, check=verified)
    opened = time.perf_counter()
    if verified:
        index = FrameIndex(ds)
    else:
        with mock.patch.object(Dataset, "read_shard", unverified_read):
            index = FrameIndex(ds)
    indexed = time.perf_counter()
    windows = WindowDataset(ds, "train", window=window, normaliser=Normaliser.from_dataset(ds), index=index)
    order = WindowBatches(windows.groups(), batch, seed=0, shuffle=True)
    for item in loader(windows, order, workers, torch.device("cpu")):
        item["frames"].sum()  # touch the batch
    done = time.perf_counter()
    return {"open": opened - start, "index": indexed - opened, "epoch": done - indexed, "total": done - start}


def hash_rate(data: Path) -> tuple[int, float]:
    """Bytes of all shards and their sha256 time alone (read + hash, page cache warm)."""
    ds = open_dataset(data)
    start = time.perf_counter()
    size = 0
    for path in ds.shard_paths():
        content = path.read_bytes()
        hashlib.sha256(content).hexdigest()
        size += len(content)
    return size, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, default=Path("/tmp/hw_bench"))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--window", type=int, default=4)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--workers", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    runs: dict[bool, list[Times]] = {True: [], False: []}
    for rep in range(args.repeats + 1):
        for verified in (False, True) if rep % 2 else (True, False):  # alternate which goes first
            times = epoch(args.data, verified, args.window, args.batch, args.workers)
            if rep > 0:
                runs[verified].append(times)
    size, hashing = hash_rate(args.data)
    ds = open_dataset(args.data)
    load = load_average()
    print(f"`python benchmarks/hash_on_read.py --data {args.data} --repeats {args.repeats} "
          f"--workers {args.workers}`, {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC, "
          f"{platform.machine()} {os.cpu_count()} cores, load average {load}.")  # fmt: skip
    print(f"Dataset: {ds.info.episodes} episodes, {ds.info.frames} frames, {len(ds.info.shards)} shards, "
          f"{size / 1e6:.1f} MB of shards; sha256 of them all alone: {hashing:.3f} s "
          f"({size / 1e6 / hashing:.0f} MB/s). Medians of {args.repeats} runs, s:\n")  # fmt: skip
    print(f"| | open | index | train epoch (window {args.window}, batch {args.batch}) | total |")
    print("|---|---:|---:|---:|---:|")
    med = {v: {k: statistics.median(t[k] for t in runs[v]) for k in runs[v][0]} for v in runs}
    for verified, name in ((False, "unverified (before)"), (True, "verified (now)")):
        m = med[verified]
        print(f"| {name} | {m['open']:.3f} | {m['index']:.3f} | {m['epoch']:.2f} | {m['total']:.2f} |")
    ratios = " | ".join(f"{med[True][k] / med[False][k]:.2f}" for k in ("open", "index", "epoch", "total"))
    print(f"| ratio verified / unverified | {ratios} |")
    # All verification happens at open and index time; the epoch runs the same code both ways, so its
    # spread is the machine's noise and the cost is the difference of the fixed parts.
    extra = sum(med[True][k] - med[False][k] for k in ("open", "index"))
    epoch_s = statistics.median(t["epoch"] for v in runs for t in runs[v])
    print(f"\nVerification (open + index) adds {extra:.3f} s: {extra / epoch_s:.1%} of a train epoch "
          f"({epoch_s:.2f} s, median of both ways).")  # fmt: skip


if __name__ == "__main__":
    main()
