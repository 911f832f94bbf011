"""The episodes of `karnet eval-drive` and of the drive table: their seeds, driving them, their summary.

Every policy is driven on the same seeds (`episode_seeds`), so every row of a comparison meets the same
traffic and sensor noise.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from karnet_data.stages.targets import Command
from karnet_models.experiment.closed_loop.environment import DriveConfig, EpisodeResult, Step, run_episode
from karnet_models.experiment.closed_loop.episode_mcap import DriveMcap
from karnet_models.experiment.closed_loop.policies import Policy

EVAL_EPISODES = 10  # `karnet eval-drive` defaults
EVAL_SEED = 0


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """The seeds of `episodes` episodes (`karnet eval-drive --seed`): the same for every policy."""
    children = np.random.SeedSequence(seed).spawn(episodes)
    return [int(child.generate_state(1)[0]) for child in children]


def drive_episodes(
    policy: Policy,
    config: DriveConfig,
    seeds: list[int],
    *,
    mcap: Path | None = None,
    notify: Callable[[str], None] | None = None,
) -> list[EpisodeResult]:
    """One episode per seed, each also written to MCAP/episode-K.mcap where `mcap` is given."""
    results = []
    for k, seed in enumerate(seeds):
        results.append(_episode(policy, config, seed, None if mcap is None else mcap / f"episode-{k}.mcap"))
        if notify is not None:
            notify(
                f"{policy.name}: episode {k + 1}/{len(seeds)}, route completion {results[-1].route_completion:.3f}"
            )
    return results


def _episode(policy: Policy, config: DriveConfig, seed: int, mcap: Path | None) -> EpisodeResult:
    if mcap is None:
        return run_episode(policy, config, seed)
    with DriveMcap(mcap) as out:

        def record(step: Step) -> None:
            # A planning policy (driving.policy.WaypointPolicy) shows its plan; others leave it empty.
            out.write(
                step, getattr(policy, "last_waypoints", None), getattr(policy, "last_speed_mps", math.nan)
            )

        return run_episode(policy, config, seed, record)


def summarise_episodes(results: list[EpisodeResult]) -> dict[str, Any]:
    """The eval-drive metrics: means over episodes, infractions per km over the total distance."""
    km = sum(r.distance_m for r in results) / 1000.0
    return {
        "episodes": len(results),
        "route_completion": float(np.mean([r.route_completion for r in results])),
        "collisions_per_km": sum(r.collision for r in results) / km if km else math.inf,
        "offroad_per_km": sum(r.offroad for r in results) / km if km else math.inf,
        "distance_m": float(np.mean([r.distance_m for r in results])),
        "mean_speed_mps": float(np.mean([r.mean_speed_mps for r in results])),
        "command_names": {c.value: c.name.lower() for c in Command},
    }
