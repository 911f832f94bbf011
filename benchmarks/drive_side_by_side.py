"""Closed-loop episodes per minute on one process against `--workers` processes side by side
(`closed_loop.side_by_side`), the same episodes and policy; checks that both give the same results.

The policy is a trained waypoint run (`--model`, the --out of `karnet train waypoints`: the frozen KARNet
computes its features every decision, as in `reproduce --drive`) or a built-in one (`--policy`). Each
setting is timed in turn, twice, so a change of load on a shared machine hits both; the pool's start
(its workers import torch and highway-env) is inside the timed span, as every `drive_episodes` call pays it.

    python benchmarks/drive_side_by_side.py --model runs/wp [--episodes 6] [--workers 2]
    python benchmarks/drive_side_by_side.py --policy copycat
"""

from __future__ import annotations

import argparse
import datetime
import platform
import statistics
import time
from pathlib import Path

import torch
from bench_env import load_average

from karnet_data.stages.frame_pool import available_cores
from karnet_models.driving.policy import WaypointPolicy
from karnet_models.experiment.closed_loop.environment import DriveConfig, EpisodeResult
from karnet_models.experiment.closed_loop.episodes import drive_episodes, episode_seeds
from karnet_models.experiment.closed_loop.policies import BUILTIN_POLICIES, Policy
from karnet_models.training.waypoints import load_waypoint_net


def timed(policy: Policy, seeds: list[int], workers: int) -> tuple[float, list[EpisodeResult]]:
    start = time.perf_counter()
    results = drive_episodes(policy, DriveConfig(), seeds, workers=workers)
    return time.perf_counter() - start, results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path)
    parser.add_argument("--policy", choices=sorted(BUILTIN_POLICIES), default="copycat")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--workers", type=int, default=available_cores())
    args = parser.parse_args()
    torch.set_num_threads(1)  # as `karnet reproduce` drives
    policy: Policy
    if args.model is not None:
        net, run_config = load_waypoint_net(args.model)
        policy = WaypointPolicy(net, run_config.data.normaliser)
    else:
        policy = BUILTIN_POLICIES[args.policy]()
    seeds = episode_seeds(0, args.episodes)
    walls: dict[int, list[float]] = {1: [], args.workers: []}
    results: dict[int, list[EpisodeResult]] = {}
    for _ in range(2):
        for workers in walls:
            wall, results[workers] = timed(policy, seeds, workers)
            walls[workers].append(wall)
    same = [r.record() for r in results[1]] == [r.record() for r in results[args.workers]]
    one, many = statistics.median(walls[1]), statistics.median(walls[args.workers])
    print(f"{datetime.date.today()} {platform.machine()} {platform.processor() or ''} load {load_average()}")
    print(f"{policy.name}: {args.episodes} episodes, {sum(len(r.path) for r in results[1])} decisions")
    print(
        f"1 process: {one:.1f} s; {args.workers} side by side: {many:.1f} s; speed-up {one / many:.2f}x; "
        f"same results: {same}"
    )


if __name__ == "__main__":
    main()
