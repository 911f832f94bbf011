"""The episodes of `karnet eval-drive` and of the drive table: their seeds, driving them, their summary.

Every policy is driven on the same seeds (`episode_seeds`), so every row of a comparison meets the same
traffic and sensor noise, and none is a seed any training episode used (`check_disjoint` against the
dataset's `train_seeds`). An episode starts at a random point of the track (`rollout.start_episode`), so
the hand-overs spread around the whole loop, as the dataset's episodes do. An infraction is a collision
or leaving the road (each ends the episode): `infractions_per_km` counts them per km driven, as the
paper's CARLA table does.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from karnet_data.config import from_dict
from karnet_data.errors import ConfigError
from karnet_data.format.dataset import Dataset, open_dataset
from karnet_data.sources.highway.dagger import dagger_seeds
from karnet_data.sources.highway.rollout import HighwayConfig, recipe_seeds
from karnet_data.stages.targets import Command
from karnet_models.experiment.closed_loop.environment import DriveConfig, EpisodeResult, Step, run_episode
from karnet_models.experiment.closed_loop.episode_mcap import DriveMcap
from karnet_models.experiment.closed_loop.policies import Policy
from karnet_models.experiment.closed_loop.side_by_side import run_side_by_side
from karnet_models.experiment.stats import drive_intervals

log = logging.getLogger(__name__)

EVAL_EPISODES = 10  # `karnet eval-drive` defaults
EVAL_SEED = 0
# Evaluation episodes draw from a seed stream of their own ("eval"), never from a dataset's
# (`SeedSequence(recipe seed).spawn`), so no evaluation replays a training episode's traffic.
EVAL_STREAM = 0x6576616C


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """The seeds of `episodes` evaluation episodes (`karnet eval-drive --seed`): the same for every policy."""
    children = np.random.SeedSequence([EVAL_STREAM, seed]).spawn(episodes)
    return [int(child.generate_state(1)[0]) for child in children]


def highway_recipe_of(ds: Dataset) -> HighwayConfig | None:
    """The simulator recipe of a highway dataset, or of a DAgger dataset's base; None for other sources."""
    source = ds.recipe.source or {}
    if source.get("name") == "dagger":
        source = source["base"]
    elif source.get("name") != "highway":
        return None
    fields = {k: v for k, v in source.items() if k != "name"}
    return from_dict(HighwayConfig, fields, f"{ds.where}: provenance.source")


def train_seeds(ds: Dataset) -> list[int]:
    """The episode seeds a highway or DAgger dataset's recipe simulated ([] for a source without seeds)."""
    source = ds.recipe.source or {}
    if source.get("name") == "dagger":
        return dagger_seeds(source)
    recipe = highway_recipe_of(ds)
    return [] if recipe is None else recipe_seeds(recipe)


def dataset_camera(config: DriveConfig, ds: Dataset) -> DriveConfig:
    """The closed loop with the camera a highway (or DAgger) dataset recorded (its view, forward camera
    and frame size), so a policy sees frames like those it learned from; other sources leave `config`."""
    recorded = highway_recipe_of(ds)
    if recorded is None:
        return config
    highway = dataclasses.replace(
        config.highway,
        view=recorded.view,
        front=recorded.front,
        image_px=recorded.image_px,
        scaling_px_per_m=recorded.scaling_px_per_m,
    )
    return dataclasses.replace(config, highway=highway)


def check_disjoint(eval_seeds: list[int], trained: list[int]) -> None:
    """Refuse evaluation seeds that a training episode used."""
    shared = sorted(set(eval_seeds) & set(trained))
    if shared:
        raise ConfigError(
            f"evaluation seeds {shared[:3]} are training episodes of the dataset; pass another --seed"
        )


def drive_episodes(
    policy: Policy,
    config: DriveConfig,
    seeds: list[int],
    *,
    mcap: Path | None = None,
    notify: Callable[[str], None] | None = None,
    workers: int = 1,
) -> list[EpisodeResult]:
    """One episode per seed, each also written to MCAP/episode-K.mcap where `mcap` is given; on up to
    `workers` processes (`side_by_side`: the same results for any count)."""
    paths = [None if mcap is None else mcap / f"episode-{k}.mcap" for k in range(len(seeds))]
    driven = run_side_by_side(
        _episode, policy, [(config, s, p) for s, p in zip(seeds, paths, strict=True)], workers
    )
    results = []
    for k, result in enumerate(driven):
        results.append(result)
        if notify is not None:
            notify(
                f"{policy.name}: episode {k + 1}/{len(seeds)}, route completion {results[-1].route_completion:.3f}"
            )
    return results


def record_extremes(policy: Policy, config: DriveConfig, results: list[EpisodeResult], into: Path) -> None:
    """Drive the worst and the best of `results` again into INTO/worst.mcap and INTO/best.mcap: the
    same seed drives the same episode (a warning says if it did not)."""
    order = sorted(results, key=lambda r: (r.route_completion, r.seed))
    into.mkdir(parents=True, exist_ok=True)
    for name, result in (("worst", order[0]), ("best", order[-1])):
        again = _episode(policy, config, result.seed, into / f"{name}.mcap")
        if again.route_completion != result.route_completion:
            log.warning("%s: episode %d drove differently when recorded", policy.name, result.seed)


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


def evaluate_policy(
    policy: Policy,
    config: DriveConfig,
    *,
    seed: int,
    episodes: int,
    dataset: Path | str | None = None,
    mcap: Path | None = None,
    workers: int = 1,
) -> dict[str, Any]:
    """`karnet eval-drive`'s report: the episodes of `seed`, checked against the training seeds of
    `dataset` (the one the policy learned from, when it learned; its camera too), their summary and 95 %
    intervals; `workers` processes drive the episodes."""
    evaluation = episode_seeds(seed, episodes)
    trained: list[int] = []
    if dataset is not None:
        ds = open_dataset(dataset)
        trained, config = train_seeds(ds), dataset_camera(config, ds)
    check_disjoint(evaluation, trained)
    results = drive_episodes(policy, config, evaluation, mcap=mcap, workers=workers)
    records = [r.record() for r in results]
    return {
        "policy": policy.name,
        "env": config.highway.env_id,
        "seed": seed,
        **summarise_episodes(results),
        **drive_intervals([records]),
        "eval_seeds": evaluation,
        "train_seeds": trained,
        "records": records,
    }


def summarise_episodes(results: list[EpisodeResult]) -> dict[str, Any]:
    """The eval-drive metrics: means over episodes, infractions per km over the total distance."""
    km = sum(r.distance_m for r in results) / 1000.0
    return {
        "episodes": len(results),
        "route_completion": float(np.mean([r.route_completion for r in results])),
        "collisions_per_km": sum(r.collision for r in results) / km if km else math.inf,
        "offroad_per_km": sum(r.offroad for r in results) / km if km else math.inf,
        "infractions_per_km": sum(r.collision or r.offroad for r in results) / km if km else math.inf,
        "distance_m": float(np.mean([r.distance_m for r in results])),
        "mean_speed_mps": float(np.mean([r.mean_speed_mps for r in results])),
        "command_names": {c.value: c.name.lower() for c in Command},
    }
