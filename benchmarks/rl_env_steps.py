"""Closed-loop throughput: RL environment steps per second (`closed_loop.rl_env.DriveEnv`) against the
decisions per second of `eval-drive` (`closed_loop.environment.run_episode`), the same policy.

Both run a trained waypoint run (`--model`, the --out of `karnet train waypoints`): eval-drive's
episodes under its WaypointPolicy, and DriveEnv's steps with that policy's actions (what the RL agent's
imitation start does), on the same evaluation seeds and closed loop; each timed in turn, twice, after
one untimed episode, so a change of load on a shared machine hits both. Prints decisions/s of each and
their ratio, and where the time of one env step goes (render, physics, features, the rest).

With `--envs N` (N > 1) it also times N DriveEnvs side by side in Stable-Baselines3's SubprocVecEnv (one
process each, one torch thread each, training episodes drawn from each env's seed), the actions computed
in this process from the observations by the same waypoint network (its FOLLOW branch): env steps/s
summed over the envs, against one env in the same run.

    python benchmarks/rl_env_steps.py --model runs/wp [--episodes 3] [--threads 1] [--envs 2]
"""

from __future__ import annotations

import argparse
import cProfile
import datetime
import functools
import platform
import pstats
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from bench_env import load_average

from karnet_data.stages.targets import Command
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


def make_env(model: Path) -> DriveEnv:
    """One DriveEnv on the waypoint run's frozen KARNet (built in the worker process)."""
    torch.set_num_threads(1)
    net, run_config = load_waypoint_net(model)
    features = policy_features(WaypointPolicy(net, run_config.data.normaliser))
    return DriveEnv(features, net.config.in_features, DriveConfig())


@torch.no_grad()
def vector_rate(model: Path, envs: int, steps: int) -> float:
    """Env steps/s of `envs` DriveEnvs in a SubprocVecEnv, `steps` vector steps after one untimed."""
    from stable_baselines3.common.vec_env import SubprocVecEnv

    net, _ = load_waypoint_net(model)
    follow = torch.full((envs,), int(Command.FOLLOW))
    vec = SubprocVecEnv([functools.partial(make_env, model) for _ in range(envs)])
    vec.seed(0)  # env i draws its training episodes from seed i
    obs = vec.reset()

    def act(obs: np.ndarray) -> np.ndarray:
        features = torch.as_tensor(obs) * net.feature_std + net.feature_mean  # the observation is z-scored
        waypoints, speed = net(features, follow)
        return np.stack([unscaled_action(w, float(v)) for w, v in zip(waypoints.numpy(), speed, strict=True)])

    obs = vec.step(act(obs))[0]
    start = time.perf_counter()
    for _ in range(steps):
        obs = vec.step(act(obs))[0]
    rate = envs * steps / (time.perf_counter() - start)
    vec.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--envs", type=int, default=1, help="also time this many envs side by side")
    parser.add_argument("--vector-steps", type=int, default=300, help="steps of each env in that timing")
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
    if args.envs > 1:
        one = vector_rate(args.model, 1, args.vector_steps)
        many = vector_rate(args.model, args.envs, args.vector_steps)
        print(
            f"SubprocVecEnv: 1 env {one:.1f} env steps/s; {args.envs} envs {many:.1f} env steps/s "
            f"({many / one:.2f}x)"
        )


if __name__ == "__main__":
    main()
