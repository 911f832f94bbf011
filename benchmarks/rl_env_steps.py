"""Closed-loop throughput: RL environment steps per second (`closed_loop.rl_env.DriveEnv`) against the
decisions per second of `eval-drive` (`closed_loop.environment.run_episode`), the same policy.

Both run a trained waypoint run (`--model`, the --out of `karnet train waypoints`): eval-drive's
episodes under its WaypointPolicy, and DriveEnv's steps with that policy's actions (what the RL agent's
imitation start does), on the same evaluation seeds and closed loop; each timed in turn, twice, after
one untimed episode, so a change of load on a shared machine hits both. Prints decisions/s of each and
their ratio, and where the time of one env step goes (render, physics, features, the rest).

    python benchmarks/rl_env_steps.py --model runs/wp [--episodes 3] [--threads 1]
"""

from __future__ import annotations

import argparse
import cProfile
import datetime
import platform
import pstats
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from bench_env import load_average

from karnet_models.driving.policy import WaypointPolicy
from karnet_models.experiment.closed_loop.environment import DriveConfig, run_episode
from karnet_models.experiment.closed_loop.episodes import episode_seeds
from karnet_models.experiment.closed_loop.rl_env import DriveEnv, policy_features, unscaled_action
from karnet_models.training.waypoints import load_waypoint_net


def eval_drive_rate(policy: WaypointPolicy, config: DriveConfig, seeds: list[int]) -> float:
    start, decisions = time.perf_counter(), 0
    for seed in seeds:
        result = run_episode(policy, config, seed)
        decisions += len(result.path)
    return decisions / (time.perf_counter() - start)


def env_rate(env: DriveEnv, policy: WaypointPolicy, seeds: list[int]) -> float:
    start, steps = time.perf_counter(), 0
    for seed in seeds:
        env.reset(options={"episode_seed": seed})
        done = False
        while not done:
            action = unscaled_action(*policy.plan(env.observation)).astype(np.float32)
            _, _, terminated, truncated, _ = env.step(action)
            done, steps = terminated or truncated, steps + 1
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    net, run_config = load_waypoint_net(args.model)
    policy = WaypointPolicy(net, run_config.data.normaliser)
    config = DriveConfig()
    env = DriveEnv(policy_features(policy), net.config.in_features, config)
    seeds = episode_seeds(0, args.episodes)
    eval_drive_rate(policy, config, seeds[:1])  # untimed: imports, first renders
    rates: dict[str, list[float]] = {"eval-drive": [], "DriveEnv": []}
    for _ in range(2):
        rates["eval-drive"].append(eval_drive_rate(policy, config, seeds))
        rates["DriveEnv"].append(env_rate(env, policy, seeds))
    profile = cProfile.Profile()
    profile.runcall(env_rate, env, policy, seeds[:1])
    stats = pstats.Stats(profile)
    total = max(stats.total_tt, 1e-9)  # type: ignore[attr-defined]
    parts = {"render": "render_camera", "physics": "road.py:479(step)", "features": "(features)"}
    shares = {}
    for name, needle in parts.items():
        cum = [v[3] for k, v in stats.stats.items() if needle in f"{k[0]}:{k[1]}({k[2]})"]  # type: ignore[attr-defined]
        shares[name] = max(cum, default=0.0) / total
    env.close()
    drive, step = statistics.median(rates["eval-drive"]), statistics.median(rates["DriveEnv"])
    print(f"{datetime.date.today()} {platform.machine()} {platform.processor() or ''} load {load_average()}")
    print(f"eval-drive: {drive:.1f} decisions/s; DriveEnv: {step:.1f} env steps/s; ratio {step / drive:.2f}")
    print("one env step: " + ", ".join(f"{k} {v:.0%}" for k, v in shares.items()))


if __name__ == "__main__":
    main()
