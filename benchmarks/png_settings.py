"""PNG settings of the frame encoder: encode time and bytes per 256x256 grey frame, against level 1 with
libpng's defaults (what karnet used before, and what the ingest floor uses), in one run.

Frames: the generated Udacity-shaped ones (`bag_factory.frame_bgr`, texture 12: ~48 kB JPEGs; texture 0:
smooth ~4 kB ones) and, where `../shared/fixtures/real/` is present, the three real 640x480 / 224x171
JPEG frames of `ctu_image_transport_codecs_compressed.bag`; each squared as the pipeline does
(`stages.images.to_square`). One thread; the best of --repeats passes over --frames frames. Every
setting is checked lossless on every frame.

    python benchmarks/png_settings.py [--frames 200] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from bench_env import load_average

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # the test factory

from karnet_data.format.images import decode_image  # noqa: E402
from karnet_data.stages.images import ImageConfig, encode, to_square  # noqa: E402

REAL = REPO.parent / "shared" / "fixtures" / "real" / "ctu_image_transport_codecs_compressed.bag"
SETTINGS = [
    ("default", "adaptive"),  # the baseline: OpenCV's level-1 defaults
    ("default", "avg"),
    ("huffman", "up"),
    ("rle", "up"),  # karnet's default
    ("rle", "paeth"),
    ("rle", "avg"),
]


def generated(count: int, texture: float) -> list[np.ndarray]:
    from tests.karnet_data import bag_factory as bf

    config = ImageConfig()
    return [
        to_square(np.asarray(cv2.cvtColor(bf.frame_bgr(i, i / 20, texture), cv2.COLOR_BGR2GRAY)), config)
        for i in range(count)
    ]


def real_frames() -> list[np.ndarray]:
    if not REAL.is_file():
        return []
    from rosbags.highlevel import AnyReader

    frames = []
    with AnyReader([REAL]) as reader:
        for conn, _t, raw in reader.messages():
            message: Any = reader.deserialize(raw, conn.msgtype)
            if "jpeg" in message.format:
                grey = cv2.imdecode(np.frombuffer(message.data, np.uint8), cv2.IMREAD_GRAYSCALE)
                frames.append(to_square(np.asarray(grey), ImageConfig()))
    return frames


def measure(frames: list[np.ndarray], config: ImageConfig, repeats: int) -> tuple[float, float]:
    """Best ms per frame over the passes, and mean bytes per frame."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        encoded = [encode(f, config) for f in frames]
        best = min(best, (time.perf_counter() - start) / len(frames))
    for frame, data in zip(frames, encoded, strict=True):
        assert np.array_equal(decode_image(data), frame), "not lossless"
    return best * 1e3, float(np.mean([len(d) for d in encoded]))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    sets = {
        "generated, texture 12": generated(args.frames, 12.0),
        "generated, smooth": generated(args.frames, 0.0),
    }
    if real := real_frames():
        sets["real CTU frames (3)"] = real * max(1, args.frames // len(real))
    load = load_average()
    print(f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.machine()}, {len(os.sched_getaffinity(0))} cores, "
          f"load average {load}, OpenCV {cv2.__version__}; level 1, one thread, best of {args.repeats}")  # fmt: skip
    print("\n| frames | strategy | filter | ms/frame | vs baseline | bytes/frame | vs baseline |")
    print("|---|---|---|---:|---:|---:|---:|")
    for name, frames in sets.items():
        base_ms, base_bytes = measure(
            frames, ImageConfig(png_strategy="default", png_filter="adaptive"), args.repeats
        )
        for strategy, row_filter in SETTINGS:
            config = ImageConfig(png_strategy=strategy, png_filter=row_filter)  # type: ignore[arg-type]
            ms, size = measure(frames, config, args.repeats)
            print(f"| {name} | {strategy} | {row_filter} | {ms:.2f} | {ms / base_ms:.2f} | {size:,.0f} "
                  f"| {size / base_bytes:.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()
