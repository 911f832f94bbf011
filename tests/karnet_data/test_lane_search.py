"""The vectorised closest-lane search against highway-env's own, on the tracks karnet drives."""

from __future__ import annotations

import os
import warnings
from typing import Any

import numpy as np
import pytest

from karnet_data.sources.highway.lane_search import speed_up_lane_search

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


def _network(env_id: str) -> Any:
    import gymnasium as gym
    import highway_env  # noqa: F401

    warnings.filterwarnings("ignore", message=r".*is out of date.*")
    env = gym.make(env_id)
    env.reset(seed=0)
    unwrapped: Any = env.unwrapped
    network = unwrapped.road.network
    env.close()
    return network


def _queries(network: Any, rng: np.random.Generator) -> list[tuple[np.ndarray, float | None]]:
    """Random points near the lanes, every lane's ends (where two lanes tie), and no heading at all."""
    out: list[tuple[np.ndarray, float | None]] = []
    for lane in network.lanes_list():
        for s in (0.0, lane.length, *rng.uniform(-5, lane.length + 5, 6)):
            p = lane.position(s, rng.uniform(-6, 6))
            out += [(p, lane.heading_at(s)), (p, float(rng.uniform(-4, 4))), (p, None)]
        out.append((lane.position(lane.length, 0.0), lane.heading_at(lane.length)))
    return out


@pytest.mark.parametrize("env_id", ["racetrack-v0", "highway-v0", "roundabout-v0"])
def test_the_closest_lane_is_highway_envs_for_every_query(env_id: str) -> None:
    network = _network(env_id)
    queries = _queries(network, np.random.default_rng(7))
    expected = [network.get_closest_lane_index(p, h) for p, h in queries]
    speed_up_lane_search(network)
    assert [network.get_closest_lane_index(p, h) for p, h in queries] == expected
    assert len(queries) >= 100


def test_a_position_that_is_not_finite_gets_highway_envs_answer() -> None:
    network = _network("racetrack-v0")
    nan = np.array([np.nan, 0.0])
    expected = network.get_closest_lane_index(nan, 0.0)
    speed_up_lane_search(network)
    assert network.get_closest_lane_index(nan, 0.0) == expected


@pytest.mark.parametrize("policy", ["oracle", "straight"])
def test_an_episode_is_the_same_with_highway_envs_own_search(policy: str, monkeypatch: Any) -> None:
    """The closed loop (the oracle keeps its lane; the straight wheel leaves the road) step by step."""
    import dataclasses

    from karnet_data.sources.highway import rollout
    from karnet_models.experiment.closed_loop.environment import DriveConfig, run_episode
    from karnet_models.experiment.closed_loop.policies import BUILTIN_POLICIES

    config = dataclasses.replace(DriveConfig(), route_m=40.0, time_limit_s=6.0)
    fast = run_episode(BUILTIN_POLICIES[policy](), config, 11)
    monkeypatch.setattr(rollout, "speed_up_lane_search", lambda network: None)
    own = run_episode(BUILTIN_POLICIES[policy](), config, 11)
    assert fast.record() == own.record()
    np.testing.assert_array_equal(fast.path, own.path)
    assert len(fast.path) > 20
