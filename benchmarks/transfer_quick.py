"""Wall time of `karnet reproduce --data D --quick` (the sim-to-real table) on a 2-drive Udacity-shaped
dataset, against its 15-minute budget, with where the time went.

The drives are highway-env episodes seen by the forward camera, written as Udacity bags (JPEG centre
camera at --camera-hz, IMU 100 Hz, GNSS 1 Hz, steering and brake-info reports at 50 Hz;
tests/karnet_data/sim_bag.py) and ingested with `karnet ingest udacity`, as a user's drives would be.
`reproduce` then builds its own sim data (the front-view recipe at the drives' rate) and trains the
table, as a user's first run does. Each step runs as its own `karnet` process.

    python benchmarks/transfer_quick.py --work /tmp/transfer [--seconds 60] [--camera-hz 10]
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

from bench_env import load_average

ROOT = Path(__file__).resolve().parents[1]
BUDGET_S = 15 * 60


def timed(args: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "karnet_cli", *args], check=True, cwd=ROOT, stdout=subprocess.DEVNULL
    )
    return time.perf_counter() - start


def write_bags(folder: Path, seconds: float, camera_hz: int) -> float:
    sys.path.insert(0, str(ROOT))
    from tests.karnet_data.sim_bag import udacity_like, write_sim_drives

    start = time.perf_counter()
    write_sim_drives(folder, udacity_like(camera_hz=camera_hz, steps=round(seconds * camera_hz)))
    return time.perf_counter() - start


def stage_times(runs: Path) -> dict[str, float]:
    """Seconds per kind of run, from each run folder's first and last file."""
    out: dict[str, float] = {}
    for run in sorted(p for p in runs.glob("*/*") if p.is_dir()):
        stamps = [f.stat().st_mtime for f in run.rglob("*") if f.is_file()]
        kind = run.name.split("-")[0]
        out[kind] = out.get(kind, 0.0) + (max(stamps) - (run / "config.json").stat().st_mtime)
    return {k: round(v, 1) for k, v in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--seconds", type=float, default=60.0, help="length of each drive")
    parser.add_argument("--camera-hz", type=int, default=10)
    args = parser.parse_args()
    shutil.rmtree(args.work, ignore_errors=True)
    bags, real, out = args.work / "bags", args.work / "real", args.work / "out"
    load = load_average()
    write_s = write_bags(bags, args.seconds, args.camera_hz)
    ingest_s = timed(["ingest", "udacity", str(bags), "--out", str(real)])
    reproduce_s = timed(["reproduce", "--data", str(real), "--quick", "--out", str(out)])
    results = json.loads((out / "results.json").read_text())
    info = json.loads((real / "meta" / "info.json").read_text())
    print(f"# {datetime.date.today()} {platform.node()} {platform.machine()}, load before {load}")
    print(f"drives: 2 x {args.seconds:g} s at {args.camera_hz} Hz, {info['frames']} frames")
    print(f"write bags {write_s:.1f} s, ingest udacity {ingest_s:.1f} s")
    print(
        f"reproduce --data --quick: {reproduce_s:.1f} s = {reproduce_s / BUDGET_S:.2f} of the 15-min budget"
    )
    print("training time per kind of run (s):", stage_times(out / "runs"))
    for init, row in results["transfer"].items():
        for input_, cell in row.items():
            print(
                f"{init:>10} {input_:<13} accuracy {cell['accuracy_mean']:.3f} ± {cell['accuracy_std']:.3f}"
                f"  balanced {cell['balanced_accuracy_mean']:.3f} ± {cell['balanced_accuracy_std']:.3f}"
            )
    for name, cell in results["baselines"].items():
        print(f"{'baseline':>10} {name:<16} balanced {cell['balanced_accuracy_mean']:.3f}")


if __name__ == "__main__":
    main()
