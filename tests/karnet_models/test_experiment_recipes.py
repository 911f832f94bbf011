"""The experiment layer's recipes and episode bookkeeping, without training or driving."""

from __future__ import annotations

import dataclasses
import math

from karnet_data.sources.highway.rollout import HighwayConfig
from karnet_models.experiment import recipes
from karnet_models.experiment.closed_loop.environment import DriveConfig, EpisodeResult
from karnet_models.experiment.closed_loop.episodes import episode_seeds, summarise_episodes


def test_the_drive_recipe_is_the_highway_recipe_with_the_measured_steering_impulses() -> None:
    for profile in ("quick", "standard", "paper"):
        drive = recipes.drive_recipe(profile)
        assert drive.steering_impulse_rad == recipes.DRIVE_STEERING_IMPULSE_RAD > 0
        assert dataclasses.replace(drive, steering_impulse_rad=0.0) == recipes.highway_recipe(profile)
    assert recipes.highway_recipe("quick") == recipes.highway_recipe("standard") == HighwayConfig()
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
