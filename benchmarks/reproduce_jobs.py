"""Wall time of `karnet reproduce --quick` with its stages in order (`--workers 1`) against side by side
(`--workers N`, `experiment.jobs`), the same dataset for both; checks that results.json is the same.

The dataset is built once, before either is timed, so only the training and scoring differ. Each run is its own `karnet` process; the order alternates with `--repeats 2` so a change of
load on a shared machine hits both.

    python benchmarks/reproduce_jobs.py --work /tmp/jobs [--workers 2] [--repeats 1]
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from bench_env import load_average

from karnet_models.experiment.recipes import dataset_for, highway_recipe

ROOT = Path(__file__).resolve().parents[1]


def timed(out: Path, workers: int) -> tuple[float, dict[str, Any]]:
    """One `reproduce --quick` into `out` (its dataset already there: reused); seconds and results."""
    shutil.rmtree(out / "runs", ignore_errors=True)
    start = time.perf_counter()
    args = ["reproduce", "--quick", "--out", str(out), "--workers", str(workers), "--device", "cpu"]
    subprocess.run(
        [sys.executable, "-m", "karnet_cli", *args], check=True, cwd=ROOT, stdout=subprocess.DEVNULL
    )
    wall = time.perf_counter() - start
    results = json.loads((out / "results.json").read_text())
    return wall, {k: v for k, v in results.items() if k not in ("wall_time_s", "dataset")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    out = args.work / "quick"
    print(f"{datetime.date.today()} {platform.machine()} {platform.processor() or ''} load {load_average()}")
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    dataset_for(highway_recipe("quick"), out, print, args.workers)  # what reproduce --quick then reuses
    print(f"dataset build: {time.perf_counter() - start:.0f} s")
    walls: dict[int, list[float]] = {1: [], args.workers: []}
    found: dict[int, dict[str, Any]] = {}
    for repeat in range(args.repeats):
        order = [1, args.workers] if repeat % 2 == 0 else [args.workers, 1]
        for workers in order:
            wall, found[workers] = timed(out, workers)
            walls[workers].append(wall)
            print(f"--workers {workers}: {wall:.1f} s")
    one, many = min(walls[1]), min(walls[args.workers])
    print(
        f"in order {one:.1f} s, {args.workers} side by side {many:.1f} s: speed-up {one / many:.2f}x; "
        f"same results.json: {found[1] == found[args.workers]}; load {load_average()}"
    )


if __name__ == "__main__":
    main()
