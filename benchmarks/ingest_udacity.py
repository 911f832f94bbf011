"""Frames/s of reading a Udacity-shaped bag through the source, against the codec floor.

A bag of 640x480 JPEG frames at 20 Hz (plus the vehicle topics at their real rates) is written with the
test factory. Measured in the same run, each the best of --repeats:

- floor: the same JPEG bytes, already in memory, decoded to grey + squared to 256x256 + PNG-encoded
  (karnet_data.stages.images), i.e. the codec work alone;
- source: `Drive.iter_frames()` (bag read, chunk decompression, deserialisation, decode) + the same
  square + encode, one worker;
- read_signals: the one pass over the bag that collects the camera stamps and the other streams;
- end to end: `karnet ingest udacity` (build_dataset, 1 worker), for reference;
- IMREAD_REDUCED_GRAYSCALE_2: speed and PSNR at 256x256 against the full decode.

    python benchmarks/ingest_udacity.py [--seconds 30] [--compression lz4] [--repeats 3]
"""

from __future__ import annotations

import argparse
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
from bench_env import load_average

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository, for the test factory

from karnet_data.build.pipeline import build_dataset
from karnet_data.sources.rosbag.bag_reader import BagSet
from karnet_data.sources.rosbag.drive import RosbagDrive
from karnet_data.sources.rosbag.udacity import UdacitySource
from karnet_data.stages.images import ImageConfig, encode, to_square
from karnet_data.stages.recipe import IngestConfig
from tests.karnet_data import bag_factory as bf

TOPIC = "/center_camera/image_color/compressed"
IMAGE = ImageConfig()


@dataclass
class Best:
    """Shortest wall and CPU (this process, all threads) seconds over the repeats."""

    wall_s: float = float("inf")
    cpu_s: float = float("inf")
    count: int = 0


def interleaved(runs: dict[str, Callable[[], int]], repeats: int) -> dict[str, Best]:
    """Each run `repeats` times, alternating, so that load from other processes hits all alike."""
    best = {name: Best() for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            wall, cpu = time.perf_counter(), time.process_time()
            count = run()
            b = best[name]
            b.wall_s = min(b.wall_s, time.perf_counter() - wall)
            b.cpu_s = min(b.cpu_s, time.process_time() - cpu)
            b.count = count
    return best


def jpeg_bytes(drive: RosbagDrive) -> list[bytes]:
    with BagSet([f.path for f in drive.files]) as bags:
        conns = bags.topics()[TOPIC]
        return [bytes(bags.deserialize(m).data) for m in bags.messages(conns)]


def grey(data: bytes, flag: int = cv2.IMREAD_GRAYSCALE) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    if image is None:
        raise RuntimeError("a benchmark frame does not decode")
    return np.asarray(image, dtype=np.uint8)


def floor(jpegs: list[bytes], flag: int = cv2.IMREAD_GRAYSCALE) -> int:
    for data in jpegs:
        encode(to_square(grey(data, flag), IMAGE), IMAGE)
    return len(jpegs)


def through_source(drive: RosbagDrive) -> int:
    n = 0
    for frame in drive.iter_frames():
        if frame.image is not None:
            encode(to_square(frame.image, IMAGE), IMAGE)
            n += 1
    return n


def reduced_psnr_db(jpegs: list[bytes]) -> float:
    """PSNR at 256x256 of decoding at half size (IMREAD_REDUCED_GRAYSCALE_2) against full size."""
    errors = []
    for data in jpegs[:: max(1, len(jpegs) // 50)]:
        full = to_square(grey(data), IMAGE).astype(np.float64)
        half = to_square(grey(data, cv2.IMREAD_REDUCED_GRAYSCALE_2), IMAGE).astype(np.float64)
        errors.append(np.mean((full - half) ** 2))
    return float(10 * np.log10(255.0**2 / np.mean(errors)))


def real_jpegs(path: Path) -> list[bytes]:
    """The 640x480 JPEG CompressedImages of a bag, on any topic."""
    with BagSet([str(path)]) as bags:
        conns = [c for cs in bags.topics().values() for c in cs if c[1].msgtype.endswith("CompressedImage")]
        messages = [bags.deserialize(m) for m in bags.messages(conns)]
    jpegs = [bytes(m.data) for m in messages if "jpeg" in m.format]
    return [j for j in jpegs if grey(j).shape == (480, 640)]


def end_to_end(folder: Path) -> tuple[float, int]:
    out = Path(tempfile.mkdtemp()) / "ds"
    start = time.perf_counter()
    result = build_dataset(UdacitySource([folder]), IngestConfig(), out, workers=1)
    elapsed = time.perf_counter() - start
    shutil.rmtree(out.parent)
    return elapsed, result.frames


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--compression", choices=("none", "lz4", "bz2"), default="lz4")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--texture", type=float, default=12.0, help="frame noise: 12 gives ~50 kB JPEGs")
    parser.add_argument("--real-bag", type=Path, help="a bag of real JPEGs for the reduced-decode PSNR")
    args = parser.parse_args()

    folder = Path(tempfile.mkdtemp()) / "drive"
    spec = bf.BagSpec(duration_s=args.seconds, compression=args.compression, texture=args.texture)
    start = time.perf_counter()
    written = bf.write_drive(folder, spec)
    write_s = time.perf_counter() - start
    (drive,) = UdacitySource([folder]).drives()
    assert isinstance(drive, RosbagDrive)
    jpegs = jpeg_bytes(drive)
    n = len(jpegs)

    floor(jpegs[:20])  # warm-up: cv2 and zlib initialisation
    t = interleaved(
        {
            "floor": lambda: floor(jpegs),
            "source": lambda: through_source(drive),
            "signals": lambda: len(drive.read_signals().camera_t_ns),
            "reduced": lambda: floor(jpegs, cv2.IMREAD_REDUCED_GRAYSCALE_2),
        },
        args.repeats,
    )
    e2e_s, e2e_frames = end_to_end(folder)

    def rate(name: str, extra: str = "") -> str:
        b, f = t[name], t["floor"]
        return (
            f"{b.count / b.wall_s:7.1f} frames/s ({f.wall_s / b.wall_s:.2f} x floor; CPU time "
            f"{f.cpu_s / b.cpu_s:.2f} x){extra}"
        )

    size_mb = sum(p.stat().st_size for p in written.paths) / 1e6
    both = Best(t["source"].wall_s + t["signals"].wall_s, t["source"].cpu_s + t["signals"].cpu_s, n)
    t["both"] = both
    print(f"date: {datetime.now(UTC):%Y-%m-%d %H:%M} UTC; load average {load_average()}")
    print(
        f"machine: {platform.machine()} {platform.processor() or ''}, {platform.system()}, "
        f"python {platform.python_version()}, opencv {cv2.__version__}"
    )
    print(
        f"bag: {args.seconds:g} s, {n} JPEG 640x480 frames, {args.compression} chunks, {size_mb:.1f} MB; "
        f"written in {write_s:.1f} s; best of {args.repeats}, interleaved"
    )
    print(f"floor (decode + square + PNG, bytes in memory): {n / t['floor'].wall_s:7.1f} frames/s")
    print(f"source iter_frames + square + PNG, 1 worker:    {rate('source')}")
    print(f"read_signals (one pass, all streams):           {t['signals'].wall_s:7.2f} s")
    print(f"iter_frames + read_signals:                     {rate('both')}")
    print(
        f"end to end, build_dataset 1 worker:             {e2e_frames / e2e_s:7.1f} frames/s  ({e2e_frames} frames kept)"
    )
    print(
        f"IMREAD_REDUCED_GRAYSCALE_2 instead of full:     {rate('reduced')}, "
        f"PSNR at 256x256 vs full decode {reduced_psnr_db(jpegs):.1f} dB"
    )
    if args.real_bag:
        real = real_jpegs(args.real_bag)
        print(
            f"  on the {len(real)} real JPEG frames of {args.real_bag.name}: PSNR {reduced_psnr_db(real):.1f} dB"
        )
    shutil.rmtree(folder.parent)


if __name__ == "__main__":
    main()
