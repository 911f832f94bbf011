"""`ingest udacity` with one and two workers, and peak memory against the bag's length.

Writes Udacity-shaped drives with the test factory (JPEG 640x480 frames with real-sized texture), then
- builds a dataset of two drives with --workers 1 and 2 (the ratio is the goal: >= 1.8 on 2 cores);
- reads one drive's frames (read_signals + iter_frames + square + encode) of 20 s and of 60 s in fresh
  processes and reports each one's peak RSS (the goal: it does not grow with the length).

    python benchmarks/ingest_udacity_scaling.py [--seconds 20]
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the test factory writes the bags

from karnet_data.build.pipeline import build_dataset
from karnet_data.sources.rosbag.udacity import UdacitySource
from karnet_data.stages.recipe import IngestConfig
from tests.karnet_data import bag_factory as bf


def write(folder: Path, seconds: float, seed: int) -> None:
    bf.write_drive(
        folder, bf.BagSpec(duration_s=seconds, seed=seed, texture=12.0, extras=False, gnss_sigma_m=1.0)
    )


def timed_build(root: Path, workers: int) -> tuple[float, int]:
    out = root / f"ds-{workers}"
    start = time.perf_counter()
    result = build_dataset(UdacitySource([root / "a", root / "b"]), IngestConfig(), out, workers=workers)
    return time.perf_counter() - start, result.frames


def peak_rss_child(folder: Path) -> None:
    from karnet_data.stages.images import ImageConfig, encode, to_square

    drive = UdacitySource([folder]).drives()[0]
    drive.read_signals()
    config = ImageConfig()
    for frame in drive.iter_frames():
        if frame.image is not None:
            encode(to_square(frame.image, config), config)
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)  # KiB on Linux


def peak_rss(folder: Path) -> float:
    code = f"import sys; sys.path.insert(0, {str(Path.cwd())!r}); from benchmarks.ingest_udacity_scaling import peak_rss_child; from pathlib import Path; peak_rss_child(Path({str(folder)!r}))"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    return int(out.split()[-1]) / 1024


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write(root / "a", args.seconds, 0)
        write(root / "b", args.seconds, 1)
        one_s, frames = timed_build(root, 1)
        two_s, _ = timed_build(root, 2)
        print(f"two drives of {args.seconds:.0f} s, {frames} frames")
        print(f"  1 worker : {frames / one_s:6.1f} frames/s")
        print(f"  2 workers: {frames / two_s:6.1f} frames/s  ({one_s / two_s:.2f} x one worker)")
        write(root / "long", 3 * args.seconds, 2)
        short_mb, long_mb = peak_rss(root / "a"), peak_rss(root / "long")
        print(
            f"peak RSS reading a {args.seconds:.0f} s drive: {short_mb:.0f} MiB; a {3 * args.seconds:.0f} s drive: {long_mb:.0f} MiB"
        )


if __name__ == "__main__":
    main()
