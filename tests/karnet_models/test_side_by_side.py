"""Episodes driven side by side in worker processes give the results of one process, in order."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import pytest

from karnet_models.experiment.closed_loop.environment import DriveConfig
from karnet_models.experiment.closed_loop.episodes import drive_episodes
from karnet_models.experiment.closed_loop.policies import CopycatPolicy, StraightPolicy
from karnet_models.experiment.closed_loop.side_by_side import run_side_by_side
from karnet_models.windows import StateForm

SHORT = dataclasses.replace(DriveConfig(), route_m=20.0, time_limit_s=1.5)
SEEDS = [5, 6, 7]


def test_a_trained_policy_drives_the_same_episodes_in_two_workers(tmp_path: Path) -> None:
    from karnet_models.driving.policy import WaypointPolicy
    from karnet_models.training.waypoints import load_waypoint_net
    from tests.cli.test_eval_drive_cli import _tiny_run

    net, config = load_waypoint_net(_tiny_run(tmp_path, StateForm.EGO))
    policy = WaypointPolicy(net, config.data.normaliser)
    alone = drive_episodes(policy, SHORT, SEEDS)
    told: list[str] = []
    beside = drive_episodes(policy, SHORT, SEEDS, workers=2, notify=told.append)
    assert [r.record() for r in beside] == [r.record() for r in alone]
    assert (
        [r.seed for r in beside] == SEEDS
        and len(told) == 3
        and told[0].endswith(f"episode 1/3, route completion {alone[0].route_completion:.3f}")
    )


@pytest.mark.parametrize("policy", [StraightPolicy(), CopycatPolicy()], ids=["straight", "copycat"])
def test_the_built_in_policies_travel_to_workers(policy: StraightPolicy | CopycatPolicy) -> None:
    beside = drive_episodes(policy, SHORT, SEEDS[:2], workers=2)
    assert [r.record() for r in beside] == [r.record() for r in drive_episodes(policy, SHORT, SEEDS[:2])]


def _fails(policy: object, seed: int) -> int:
    if seed == 2:
        raise ValueError(f"episode {seed} failed")
    return seed


def test_a_failed_job_raises_its_error_in_the_caller() -> None:
    with pytest.raises(ValueError, match="episode 2 failed"):
        list(run_side_by_side(_fails, StraightPolicy(), [(1,), (2,), (3,)], workers=2))


def _slow(policy: object, seconds: float) -> float:
    time.sleep(seconds)
    return seconds


def test_a_consumer_that_stops_early_does_not_wait_for_the_running_jobs() -> None:
    jobs = run_side_by_side(_slow, StraightPolicy(), [(0.0,), (30.0,), (30.0,)], workers=2)
    assert next(jobs) == 0.0
    start = time.perf_counter()
    jobs.close()  # the 30-s jobs are killed, not waited for
    assert time.perf_counter() - start < 10.0
