"""Closed-loop decisions per second with highway-env's closest-lane search against karnet's
(`sources.highway.lane_search`), the same episodes, and a check that every result is the same.

Each timed in turn, twice, after one untimed episode, so a change of load on a shared machine hits
both. The oracle drives by default (no model needed); `--model` drives a trained waypoint run instead.

    python benchmarks/lane_search.py [--episodes 3] [--model runs/wp]
"""

from __future__ import annotations

import argparse
import datetime
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import torch
from bench_env import load_average

from karnet_data.sources.highway import lane_search, rollout
from karnet_models.experiment.closed_loop.environment import DriveConfig, EpisodeResult, run_episode
from karnet_models.experiment.closed_loop.episodes import episode_seeds
from karnet_models.experiment.closed_loop.policies import OraclePolicy, Policy

FAST = lane_search.speed_up_lane_search


def drive(policy: Policy, seeds: list[int], fast: bool) -> tuple[float, list[EpisodeResult]]:
    """Decisions per second over the episodes, and their results."""
    vars(rollout)["speed_up_lane_search"] = FAST if fast else (lambda network: None)
    try:
        start, results = time.perf_counter(), [run_episode(policy, DriveConfig(), s) for s in seeds]
    finally:
        vars(rollout)["speed_up_lane_search"] = FAST
    return sum(len(r.path) for r in results) / (time.perf_counter() - start), results


def make_policy(model: Path | None) -> Any:
    if model is None:
        return OraclePolicy()
    from karnet_models.driving.policy import WaypointPolicy
    from karnet_models.training.waypoints import load_waypoint_net

    net, config = load_waypoint_net(model)
    return WaypointPolicy(net, config.data.normaliser)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--model", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    policy, seeds = make_policy(args.model), episode_seeds(0, args.episodes)
    drive(policy, seeds[:1], True)  # untimed: imports, first renders
    rates: dict[bool, list[float]] = {False: [], True: []}
    found: dict[bool, list[EpisodeResult]] = {}
    for _ in range(2):
        for fast in (False, True):
            rate, found[fast] = drive(policy, seeds, fast)
            rates[fast].append(rate)
    same = [a.record() for a in found[False]] == [b.record() for b in found[True]] and all(
        (a.path == b.path).all() for a, b in zip(found[False], found[True], strict=True)
    )
    own, ours = statistics.median(rates[False]), statistics.median(rates[True])
    print(f"{datetime.date.today()} {platform.machine()} {platform.processor() or ''} load {load_average()}")
    print(f"{'oracle' if args.model is None else args.model}, {args.episodes} episodes")
    print(f"highway-env's search: {own:.1f} decisions/s; karnet's: {ours:.1f}; {ours / own:.2f}x")
    print(f"the same results and paths: {same}")


if __name__ == "__main__":
    main()
