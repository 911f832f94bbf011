"""Frames/s of `karnet ingest highway`, and where the time goes.

Stages are timed by wrapping the functions that do them (simulation = rollout minus rendering, so the
two add up to the rollout). The floor is the rollout alone (simulate + render), measured in the same run;
end-to-end figures are given as ratios against it.

    python benchmarks/ingest_highway.py [--episodes 4] [--steps 300]
"""

from __future__ import annotations

import argparse
import platform
import shutil
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from karnet_data.build.pipeline import build_dataset
from karnet_data.format import shards
from karnet_data.sources.highway import rollout as highway
from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource
from karnet_data.stages import drive as episode
from karnet_data.stages import frame_pool
from karnet_data.stages.recipe import IngestConfig

TIMES: dict[str, float] = defaultdict(float)


def timed(name: str, func: Callable[..., Any]) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        try:
            return func(*args, **kwargs)
        finally:
            TIMES[name] += time.perf_counter() - start

    return wrapper


def instrument() -> None:
    # the names the stages call through their own module: patched there
    highway.simulate = timed("rollout", highway.simulate)
    highway.render_camera = timed("rendering", highway.render_camera)
    episode.run_ekf = timed("ekf", episode.run_ekf)  # type: ignore[attr-defined]
    frame_pool.encode = timed("encoding", frame_pool.encode)  # type: ignore[attr-defined]  # pool threads: summed
    frame_pool.to_square = timed("encoding", frame_pool.to_square)  # type: ignore[attr-defined]
    shards.ShardWriter._write = timed("writing", shards.ShardWriter._write)  # type: ignore[method-assign]


def build(config: HighwayConfig, workers: int) -> tuple[float, int]:
    out = Path(tempfile.mkdtemp()) / "hw"
    start = time.perf_counter()
    result = build_dataset(HighwaySource(config), IngestConfig(), out, workers=workers)
    elapsed = time.perf_counter() - start
    shutil.rmtree(out.parent)
    return elapsed, result.frames


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args()
    config = HighwayConfig(episodes=args.episodes, steps=args.steps)

    # Floor: the rollouts alone, in this process, after one warm-up rollout (imports, pygame init).
    HighwaySource(HighwayConfig(episodes=1, steps=2)).drives()[0].rollout()
    start = time.perf_counter()
    frames = sum(len(d.rollout().frames) for d in HighwaySource(config).drives())
    floor_s = time.perf_counter() - start

    instrument()
    one_s, n = build(config, workers=1)
    stage = dict(TIMES)
    two_s, _ = build(config, workers=2)

    stage["simulation"] = stage.pop("rollout") - stage["rendering"]
    other = one_s - sum(stage.values())
    print(f"machine: {platform.machine()} {platform.processor() or ''}, python {platform.python_version()}")
    print(f"episodes {args.episodes} x steps {args.steps}: {n} frames (floor run {frames} frames)")
    print(f"floor (simulate + render only): {frames / floor_s:.1f} frames/s")
    print(f"ingest, 1 worker : {n / one_s:.1f} frames/s  ({(n / one_s) / (frames / floor_s):.2f} x floor)")
    print(
        f"ingest, 2 workers: {n / two_s:.1f} frames/s  ({(n / two_s) / (frames / floor_s):.2f} x floor, "
        f"{one_s / two_s:.2f} x one worker)"
    )
    print("time split of the 1-worker run:")
    for name, seconds in sorted(stage.items(), key=lambda kv: -kv[1]):
        print(f"  {name:<11} {seconds:6.2f} s  {100 * seconds / one_s:5.1f} %")
    print(
        f"  {'other':<11} {other:6.2f} s  {100 * other / one_s:5.1f} %  (sensors, alignment, classes, meta, hashing)"
    )


if __name__ == "__main__":
    main()
