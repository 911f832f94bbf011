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

    from karnet_data.sources.highway.rollout import restored_vehicle_classes

    warnings.filterwarnings("ignore", message=r".*is out of date.*")
    with restored_vehicle_classes():  # intersection-v0 sets IDM parameters for the whole process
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


@pytest.mark.parametrize("env_id", ["racetrack-v0", "racetrack-large-v0", "intersection-v0", "roundabout-v0"])
def test_the_closest_lane_is_highway_envs_for_every_query(env_id: str) -> None:
    network = _network(env_id)
    queries = _queries(network, np.random.default_rng(7))
    expected = [network.get_closest_lane_index(p, h) for p, h in queries]
    speed_up_lane_search(network)
    assert [network.get_closest_lane_index(p, h) for p, h in queries] == expected
    assert len(queries) >= 100


def test_highway_envs_own_distance_decides_between_near_lanes(monkeypatch: Any) -> None:
    """With every bound off by up to a quarter of the margin, the answer is still highway-env's: its own
    distance, not the bound, picks between lanes that nearly tie (where one lane ends and the next begins)."""
    from karnet_data.sources.highway import lane_search

    network = _network("racetrack-v0")
    queries = _queries(network, np.random.default_rng(3))
    expected = [network.get_closest_lane_index(p, h) for p, h in queries]
    exact_bound, signs = lane_search._bound, np.random.default_rng(0)

    def off(*args: Any) -> float:
        return float(exact_bound(*args) + signs.choice([-1, 1]) * 2.5e-7)  # a quarter of MARGIN

    assert lane_search.MARGIN == 1e-6
    monkeypatch.setattr(lane_search, "_bound", off)
    speed_up_lane_search(network)
    assert [network.get_closest_lane_index(p, h) for p, h in queries] == expected


def test_a_position_that_is_not_finite_gets_highway_envs_answer() -> None:
    from highway_env.road.lane import StraightLane
    from highway_env.road.road import RoadNetwork

    network = RoadNetwork()
    network.add_lane("a", "b", StraightLane([0.0, 0.0], [10.0, 10.0]))  # a diagonal first: its bound is NaN
    network.add_lane("b", "c", StraightLane([0.0, 0.0], [10.0, 0.0]))
    queries = [np.array([np.inf, 0.0]), np.array([np.nan, 0.0]), np.array([5.0, 0.5])]
    with np.errstate(invalid="ignore"):  # highway-env's own dot product of inf
        expected = [network.get_closest_lane_index(p, 0.0) for p in queries]
        speed_up_lane_search(network)
        assert [network.get_closest_lane_index(p, 0.0) for p in queries] == expected


def test_a_network_with_the_search_still_pickles() -> None:
    import pickle

    network = _network("racetrack-v0")
    speed_up_lane_search(network)
    again = pickle.loads(pickle.dumps(network))
    assert again.get_closest_lane_index(np.array([10.0, 0.0]), 0.0) == network.get_closest_lane_index(
        np.array([10.0, 0.0]), 0.0
    )


def test_a_network_class_with_its_own_search_keeps_it() -> None:
    from highway_env.road.road import RoadNetwork

    class Partitioned(RoadNetwork):  # type: ignore[misc]  # as highway-env's PartitionedRoadNetwork (random-road-v0)
        def get_closest_lane_index(self, position: Any, heading: Any = None) -> Any:
            return ("own", "search", 0)

    network = Partitioned()
    speed_up_lane_search(network)
    assert network.get_closest_lane_index(np.zeros(2)) == ("own", "search", 0)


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
