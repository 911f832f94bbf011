"""`karnet ingest udacity` (defaults) against the one-thread codec floor, paired, plus memory and workers.

One generated Udacity-shaped drive (1,199 camera frames 640x480 JPEG, 6,000 IMU, 3,000 steering, 60 GNSS
messages per minute; lz4 chunks) is ingested by each tool as its own process, timed from start to exit
(interpreter start and imports included):

- floor: rosbags AnyReader, camera topic only, cv2 decode grey + centre crop + INTER_AREA 256x256 + PNG
  level 1, one thread, nothing written (`ingest_peers.FLOOR`);
- karnet: `karnet ingest udacity DRIVE --out OUT` with its defaults.

The two run paired and interleaved (ABBA: floor-karnet, then karnet-floor) for --repeats rounds, so that
load from other processes hits both alike; the table gives medians and the median of the per-round ratio.
Then karnet's peak RSS (its own, from wait4) on a --short drive against the --seconds one (and --long),
and, with --workers-check, two drives with `--workers 2` against one drive with the default threads
(frames per second). Karnet's modules are byte-compiled first (as an installed package is), because this
environment sets PYTHONDONTWRITEBYTECODE.

    python benchmarks/ingest_floor.py [--seconds 60] [--short 20] [--long 120] [--repeats 5] [--workers-check]
        [--karnet 'COMMAND']
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import re
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from bench_env import load_average

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # the test factory
sys.path.insert(0, str(REPO / "benchmarks"))

from ingest_peers import CAMERA, FLOOR  # noqa: E402


@dataclass(frozen=True)
class Run:
    wall_s: float
    cpu_s: float
    peak_mb: float
    stdout: str


def run(argv: list[str], cwd: Path) -> Run:
    """One process: wall seconds, user + system CPU seconds (wait4) and its peak RSS.

    The peak is the process's VmHWM, polled from /proc while it runs: wait4's ru_maxrss would count
    the forked copy of this (large) benchmark process before the exec.
    """
    cwd.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with open(cwd / "stdout.txt", "w") as out, open(cwd / "stderr.txt", "w") as err:
        child = subprocess.Popen(argv, cwd=cwd, stdout=out, stderr=err)
        peak_kb = 0
        while True:
            pid, status, usage = os.wait4(child.pid, os.WNOHANG)
            if pid:
                break
            peak_kb = max(peak_kb, _vm_hwm_kb(child.pid))
            time.sleep(0.02)
    wall = time.perf_counter() - start
    if os.waitstatus_to_exitcode(status):
        raise RuntimeError(f"{argv[:4]} failed: {(cwd / 'stderr.txt').read_text()[-800:]}")
    return Run(wall, usage.ru_utime + usage.ru_stime, peak_kb / 1024, (cwd / "stdout.txt").read_text())


def _vm_hwm_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return 0


KARNET = [str(Path(sys.executable).parent / "karnet")]  # --karnet replaces it (another checkout, say)


def karnet(drive: Path, out: Path, *extra: str) -> list[str]:
    shutil.rmtree(out, ignore_errors=True)
    return [*KARNET, "ingest", "udacity", str(drive), "--out", str(out), *extra]


def frames_of(stdout: str) -> int:
    found = re.search(r"frames: (\d+)", stdout)
    return int(found.group(1)) if found else 0


def write_bags(work: Path, seconds: dict[str, float]) -> dict[str, Path]:
    from tests.karnet_data import bag_factory as bf

    folders = {}
    for name, s in seconds.items():
        folders[name] = work / name
        bf.write_drive(folders[name], bf.BagSpec(duration_s=s, compression="lz4", texture=12.0))
    return folders


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=60.0, help="the timed drive's length")
    parser.add_argument("--short", type=float, default=20.0, help="a shorter drive, for peak memory")
    parser.add_argument("--long", type=float, default=0.0, help="a longer drive for peak memory (0: none)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--workers-check", action="store_true", help="two drives --workers 2 vs one drive")
    parser.add_argument("--karnet", help="the command that runs karnet (default: this venv's `karnet`)")
    args = parser.parse_args()
    if args.karnet:
        KARNET[:] = shlex.split(args.karnet)

    subprocess.run(
        [sys.executable, "-m", "compileall", "-q", str(REPO / "karnet_data"), str(REPO / "cli")], check=True
    )
    work = Path(tempfile.mkdtemp(prefix="ingest-floor-"))
    lengths = {"drive": args.seconds, "short": args.short} | ({"long": args.long} if args.long else {})
    bags = write_bags(work, lengths)
    (bag,) = sorted(bags["drive"].glob("*.bag"))
    floor_argv = [sys.executable, "-c", FLOOR, str(bag), CAMERA]

    walls: dict[str, list[float]] = {"floor": [], "karnet": []}
    cpus: dict[str, list[float]] = {"floor": [], "karnet": []}
    peaks: dict[str, list[float]] = {"floor": [], "karnet": []}
    frames = 0
    for r in range(args.repeats):
        order = ("floor", "karnet") if r % 2 == 0 else ("karnet", "floor")
        for name in order:
            argv = floor_argv if name == "floor" else karnet(bags["drive"], work / "k" / "ds")
            done = run(argv, work / "runs" / f"{r}-{name}")
            walls[name].append(done.wall_s)
            cpus[name].append(done.cpu_s)
            peaks[name].append(done.peak_mb)
            frames = frames_of(done.stdout) or frames
    ratios = [k / f for k, f in zip(walls["karnet"], walls["floor"], strict=True)]

    memory = {}
    for name in lengths:
        done = run(karnet(bags[name], work / f"m-{name}" / "ds"), work / "runs" / f"mem-{name}")
        memory[name] = done.peak_mb

    load = load_average()
    print(
        f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.machine()}, {len(os.sched_getaffinity(0))} cores, "
        f"load average after the runs {load}; {args.seconds:g}-s drive ({frames} frames written); "
        f"{args.repeats} paired rounds, ABBA order"
    )
    print("\n| tool | wall s (median) | runs | CPU s (median) | peak RSS MB |\n|---|---:|---|---:|---:|")
    for name in ("floor", "karnet"):
        runs = ", ".join(f"{w:.2f}" for w in walls[name])
        print(
            f"| {name} | {statistics.median(walls[name]):.2f} | {runs} | {statistics.median(cpus[name]):.2f} "
            f"| {max(peaks[name]):.0f} |"
        )
    ratio = statistics.median(walls["karnet"]) / statistics.median(walls["floor"])
    print(f"\nkarnet / floor: {ratio:.2f} (ratio of medians); per round {', '.join(f'{x:.2f}' for x in ratios)}, "
          f"median {statistics.median(ratios):.2f}; target <= 0.80")  # fmt: skip
    print("\n| drive | peak RSS MB (karnet, defaults) |\n|---|---:|")
    for name, s in lengths.items():
        print(f"| {s:g} s | {memory[name]:.0f} |")

    if args.workers_check:
        two = work / "two"
        from tests.karnet_data import bag_factory as bf

        spec = bf.BagSpec(duration_s=args.seconds, compression="lz4", texture=12.0)
        bf.write_drive(two / "a", spec, stem="2016-11-18-10-00-00")
        bf.write_drive(two / "b", dataclasses.replace(spec, seed=1), stem="2016-11-18-11-00-00")
        rates: dict[str, list[float]] = {"one drive, default threads": [], "two drives, --workers 2": []}
        for r in range(max(2, args.repeats // 2)):
            for name in rates if r % 2 == 0 else reversed(list(rates)):
                argv = (
                    karnet(bags["drive"], work / "w1" / "ds")
                    if name.startswith("one")
                    else karnet(two, work / "w2" / "ds", "--workers", "2")
                )
                done = run(argv, work / "runs" / f"w{r}-{name[:3]}")
                rates[name].append(frames_of(done.stdout) / done.wall_s)
        print("\n| run | frames/s (median) | runs |\n|---|---:|---|")
        for name, values in rates.items():
            print(f"| {name} | {statistics.median(values):.0f} | {', '.join(f'{v:.0f}' for v in values)} |")
    shutil.rmtree(work)


if __name__ == "__main__":
    main()
