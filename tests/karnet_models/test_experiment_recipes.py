"""The experiment layer's recipes and episode bookkeeping, without training or driving."""

from __future__ import annotations

import dataclasses
import math

import pytest

from karnet_data.errors import ConfigError
from karnet_data.sources.highway.rollout import HighwayConfig, recipe_seeds
from karnet_models.experiment import recipes
from karnet_models.experiment.closed_loop.environment import DriveConfig, EpisodeResult
from karnet_models.experiment.closed_loop.episodes import check_disjoint, episode_seeds, summarise_episodes
from karnet_models.experiment.stats import drive_intervals


def test_the_drive_recipe_is_the_highway_recipe_with_the_measured_steering_impulses() -> None:
    for profile, data in (("quick", "quick"), ("standard", "quick"), ("paper", "paper")):
        drive = recipes.drive_recipe(profile)
        assert drive.steering_impulse_rad == recipes.DRIVE_STEERING_IMPULSE_RAD > 0
        assert dataclasses.replace(drive, steering_impulse_rad=0.0) == recipes.highway_recipe(data)
    assert recipes.highway_recipe("quick") == HighwayConfig()
    assert recipes.highway_recipe("standard") == HighwayConfig(episodes=70, steps=100)  # >= 10 test episodes
    assert (recipes.highway_recipe("paper").episodes, recipes.highway_recipe("paper").steps) == (30, 400)


def test_every_profile_drives_in_the_closed_loop_of_eval_drive() -> None:
    assert recipes.closed_loop_recipe() == DriveConfig()


def test_episode_seeds_are_the_same_for_every_call_and_differ_between_episodes() -> None:
    seeds = episode_seeds(0, 5)
    assert seeds == episode_seeds(0, 5) and len(set(seeds)) == 5
    assert episode_seeds(0, 3) == seeds[:3]  # fewer episodes drive a prefix of the same ones


def _result(distance_m: float, *, collision: bool = False) -> EpisodeResult:
    return EpisodeResult(
        seed=0, route_completion=distance_m / 150.0, distance_m=distance_m, mean_speed_mps=8.0,
        collision=collision, offroad=False, duration_s=distance_m / 8.0,
    )  # fmt: skip


def test_infractions_are_counted_per_km_of_all_episodes_together() -> None:
    summary = summarise_episodes([_result(150.0), _result(50.0, collision=True)])
    assert summary["episodes"] == 2 and summary["collisions_per_km"] == 1 / 0.2
    assert summary["route_completion"] == (1.0 + 1 / 3) / 2 and summary["offroad_per_km"] == 0.0
    assert math.isinf(summarise_episodes([_result(0.0)])["collisions_per_km"])  # no distance, no rate


def test_evaluation_seeds_are_never_a_training_episodes_seed() -> None:
    evaluation = set(episode_seeds(0, 200)) | set(episode_seeds(7, 200))
    for recipe_seed in range(20):  # the recipes people build: --seed 0.. with up to 500 episodes
        trained = recipe_seeds(HighwayConfig(seed=recipe_seed, episodes=500))
        assert evaluation.isdisjoint(trained)
        check_disjoint(sorted(evaluation), trained)
    assert episode_seeds(0, 5) != recipe_seeds(HighwayConfig(seed=0, episodes=5))  # the old stream's clash
    with pytest.raises(ConfigError, match="training episodes of the dataset; pass another --seed"):
        check_disjoint([1, 2, 3], [3, 4])


def test_drive_intervals_cover_the_mean_and_shrink_with_more_episodes() -> None:
    rng = [0.2, 1.0, 0.6, 0.9, 0.4, 1.0, 0.7, 0.3]
    few = [
        [{"route_completion": r, "distance_m": 150 * r, "collision": r < 0.5, "offroad": False} for r in rng]
    ]
    many = [few[0] * 5]
    low, high = drive_intervals(few)["route_completion_ci"]
    assert low < sum(rng) / len(rng) < high
    wide, narrow = high - low, (lambda ci: ci[1] - ci[0])(drive_intervals(many)["route_completion_ci"])
    assert narrow < wide
    assert drive_intervals(few) == drive_intervals(few)  # a fixed generator: the same interval
