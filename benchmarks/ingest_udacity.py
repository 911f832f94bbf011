"""Frames/s of reading a Udacity-shaped bag through the source, against the codec floor.

A bag of 640x480 JPEG frames at 20 Hz (plus the vehicle topics at their real rates) is written with the
test factory. Measured in the same run, each the best of --repeats:

- floor: the same JPEG bytes, already in memory, decoded to grey + squared to 256x256 + PNG-encoded
  (karnet_data.images), i.e. the codec work alone;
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
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository, for the test factory

from karnet_data.images import ImageConfig, encode, to_square
from karnet_data.pipeline import IngestConfig, build_dataset
from karnet_data.sources.rosbag import BagSet, RosbagDrive
from karnet_data.sources.udacity import UdacitySource
from tests.karnet_data import bag_factory as bf

TOPIC = "/center_camera/image_color/compressed"
IMAGE = ImageConfig()


def best_of(repeats: int, run: Callable[[], int]) -> tuple[float, int]:
    """Shortest wall time of `repeats` runs, and what the run counted."""
    best, count = float("inf"), 0
    for _ in range(repeats):
        start = time.perf_counter()
        count = run()
        best = min(best, time.perf_counter() - start)
    return best, count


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
    floor_s, _ = best_of(args.repeats, lambda: floor(jpegs))
    signals_s, _ = best_of(args.repeats, lambda: len(drive.read_signals().camera_t_ns))
    source_s, frames = best_of(args.repeats, lambda: through_source(drive))
    reduced_s, _ = best_of(args.repeats, lambda: floor(jpegs, cv2.IMREAD_REDUCED_GRAYSCALE_2))
    e2e_s, e2e_frames = end_to_end(folder)

    size_mb = sum(p.stat().st_size for p in written.paths) / 1e6
    print(f"date: {datetime.now(UTC):%Y-%m-%d %H:%M} UTC")
    print(
        f"machine: {platform.machine()} {platform.processor() or ''}, {platform.system()}, python {platform.python_version()}, opencv {cv2.__version__}"
    )
    print(
        f"bag: {args.seconds:g} s, {n} JPEG 640x480 frames, {args.compression} chunks, {size_mb:.1f} MB (written in {write_s:.1f} s)"
    )
    print(f"floor (decode + square + PNG, bytes in memory): {n / floor_s:7.1f} frames/s")
    print(
        f"source iter_frames + square + PNG, 1 worker:    {frames / source_s:7.1f} frames/s  ({floor_s / source_s:.2f} x floor)"
    )
    print(
        f"read_signals (one pass, all streams):           {signals_s:7.2f} s  ({n / signals_s:.0f} camera frames/s)"
    )
    print(
        f"iter_frames + read_signals:                     {frames / (source_s + signals_s):7.1f} frames/s  ({floor_s / (source_s + signals_s):.2f} x floor)"
    )
    print(
        f"end to end, build_dataset 1 worker:             {e2e_frames / e2e_s:7.1f} frames/s  ({e2e_frames} frames kept)"
    )
    print(
        f"IMREAD_REDUCED_GRAYSCALE_2 floor:               {n / reduced_s:7.1f} frames/s  ({floor_s / reduced_s:.2f} x full), PSNR at 256x256 vs full decode {reduced_psnr_db(jpegs):.1f} dB"
    )
    if args.real_bag:
        real = real_jpegs(args.real_bag)
        print(
            f"  on the {len(real)} real JPEG frames of {args.real_bag.name}: PSNR {reduced_psnr_db(real):.1f} dB"
        )
    shutil.rmtree(folder.parent)


if __name__ == "__main__":
    main()
