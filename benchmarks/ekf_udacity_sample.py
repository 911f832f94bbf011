"""EKF figures on the real Udacity CH03_002 sample, and EKF speed in IMU samples/s.

Prints, as Markdown for benchmarks/RESULTS.md:
- the sample's figures (the same the tests pin, tests/karnet_data/test_ekf_udacity_sample.py):
  every fix, and every 20th fix (1 Hz) with all fixes compared;
- the synthetic drive of tests/karnet_data/test_ekf.py at --minutes (default 20: 120k IMU samples
  at 100 Hz, 1 Hz GNSS, 20 Hz frames): accuracy against the truth, and samples/s of `run_ekf` in
  gyro and imu_orientation mode, best of --repeats.

    python benchmarks/ekf_udacity_sample.py [--sample PATH] [--minutes 20] [--repeats 3]
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import sys
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # the repository, for the test helpers

from karnet_data.records import GNSS_COLUMNS, Stream  # noqa: E402
from karnet_data.stages.ekf import EkfConfig, EkfResult, run_ekf  # noqa: E402
from tests.karnet_data.test_ekf import errors, synthetic_drive  # noqa: E402
from tests.karnet_data.test_ekf_udacity_sample import (  # noqa: E402
    FIX_EVERY_1HZ,
    SAMPLE_NAME,
    UDACITY_SAMPLE_CONFIG,
    figures_of,
    load_sample,
)

DEFAULT_SAMPLE = REPO.parent / "shared" / "fixtures" / "real" / SAMPLE_NAME


def best_of(repeats: int, run: Callable[[], EkfResult]) -> tuple[float, EkfResult]:
    """Shortest wall time of `repeats` runs, and the last result."""
    best, result = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        result = run()
        best = min(best, time.perf_counter() - start)
    assert result is not None
    return best, result


def udacity(path: Path, repeats: int) -> None:
    sample = load_sample(path)
    print(f"## Udacity CH03_002 sample ({len(sample.frame_t_ns)} rows, 20 Hz)\n")
    print("| fixes in | fixes used | residual RMS m | to all fixes RMS / max m | velocity vs GNSS RMS m/s "
          "| corr east / north | IMU samples/s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for every, label in ((1, "every row (20 Hz)"), (FIX_EVERY_1HZ, "every 20th (1 Hz)")):
        gnss = Stream("gnss", sample.gnss.t_ns[::every], sample.gnss.values[::every], GNSS_COLUMNS)
        run = functools.partial(run_ekf, sample.imu, gnss, sample.frame_t_ns, UDACITY_SAMPLE_CONFIG)
        seconds, result = best_of(repeats, run)
        fig = figures_of(sample, result)
        print(
            f"| {label} | {fig.fixes_used} | {fig.fix_residual_rms_m:.3f} | "
            f"{fig.fix_distance_rms_m:.3f} / {fig.fix_distance_max_m:.2f} | "
            f"{fig.velocity_rms_mps:.3f} | {fig.velocity_corr_east:.4f} / "
            f"{fig.velocity_corr_north:.4f} | {len(sample.imu) / seconds:,.0f} |"
        )
    print()


def synthetic(minutes: float, repeats: int) -> None:
    drive = synthetic_drive(duration_s=60.0 * minutes)
    n = len(drive.imu)
    print(f"## Synthetic drive, {minutes:g} min: {n:,} IMU samples (100 Hz), {len(drive.gnss)} fixes, "
          f"{len(drive.frame_t_ns):,} frames\n")  # fmt: skip
    print("| attitude | position RMSE 2-D m (per axis) | speed RMSE m/s | wall s | IMU samples/s |")
    print("|---|---|---|---|---|")
    for cfg in (EkfConfig(attitude="gyro"), EkfConfig(attitude="imu_orientation")):
        run = functools.partial(run_ekf, drive.imu, drive.gnss, drive.frame_t_ns, cfg)
        seconds, result = best_of(repeats, run)
        e = errors(drive, result)
        print(
            f"| {cfg.attitude} | {e.position_rmse_m:.3f} ({e.position_axis_rmse_m:.3f}) | "
            f"{e.speed_rmse_mps:.3f} | {seconds:.2f} | {n / seconds:,.0f} |"
        )
    print()


def cpu_model() -> str:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() or "unknown CPU"
    names = [line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")]
    return names[0] if names else platform.processor() or "unknown CPU"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sample", type=Path, default=DEFAULT_SAMPLE)
    parser.add_argument("--minutes", type=float, default=20.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(
        f"machine: {cpu_model()}, {os.cpu_count()} CPU(s), {platform.machine()}, no GPU used; "
        f"Python {platform.python_version()}; {datetime.now(UTC):%Y-%m-%d %H:%M} UTC\n"
    )
    if args.sample.is_file():
        udacity(args.sample, args.repeats)
    else:
        print(f"(sample not found at {args.sample}: skipped)\n")
    synthetic(args.minutes, args.repeats)


if __name__ == "__main__":
    main()
