"""The closed loop's observations (each frame's state as the dataset computes it) and the reference policies."""

from __future__ import annotations

from typing import Any

import numpy as np

from karnet_models.driving.policy import states_of
from karnet_models.experiment.closed_loop.environment import DriveConfig, run_episode
from karnet_models.experiment.closed_loop.policies import (
    Observation,
    OraclePolicy,
    StraightPolicy,
    arc_waypoints,
)
from karnet_models.windows import StateForm


class _Recording(StraightPolicy):
    def __init__(self) -> None:
        super().__init__()
        self.seen: list[Observation] = []

    def act(self, obs: Observation) -> Any:
        self.seen.append(obs)
        return super().act(obs)


def _episode() -> list[Observation]:
    policy = _Recording()
    run_episode(policy, DriveConfig(route_m=30.0, time_limit_s=2.0), seed=3)
    return [obs for obs in policy.seen if not np.isnan(obs.corrected).any()]


def test_each_frame_keeps_the_state_it_had_when_it_was_observed() -> None:
    seen = _episode()
    assert len(seen) >= 30
    newest = [states_of(obs, StateForm.EGO) for obs in seen]  # (T, 4) corrected, predicted per window
    for k, obs in enumerate(seen[3:], start=3):
        corrected, predicted = states_of(obs, StateForm.EGO)  # the window of frames k-3 .. k
        np.testing.assert_array_equal(corrected, np.array([newest[j][0][-1] for j in range(k - 3, k + 1)]))
        np.testing.assert_array_equal(predicted, np.array([newest[j][1][-1] for j in range(k - 3, k + 1)]))
    speeds = np.array([obs.speed_mps for obs in seen])
    ekf_speed = np.array([state[0][-1, 0] for state in newest])
    assert np.abs(ekf_speed - speeds).max() < 0.5  # the EKF's speed against the CAN speed


def test_the_copycat_extends_the_current_arc() -> None:
    np.testing.assert_allclose(arc_waypoints(10.0, 0.0), [[5.0, 0.0], [10.0, 0.0]])
    radius = 20.0
    points = arc_waypoints(10.0, 10.0 / radius)  # a left turn of radius 20 m
    np.testing.assert_allclose(np.hypot(points[:, 0], points[:, 1] - radius), radius)  # on the circle
    assert (points[:, 1] > 0).all()


def test_the_oracle_completes_a_route_through_the_models_pid() -> None:
    result = run_episode(OraclePolicy(), DriveConfig(route_m=60.0, time_limit_s=10.0), seed=4)
    assert result.route_completion == 1.0 and not result.offroad


def test_paper_states_are_the_online_ekf_rows_as_they_are() -> None:
    obs = _episode()[-1]
    corrected, predicted = states_of(obs, StateForm.PAPER)
    assert corrected is obs.corrected and predicted is obs.predicted


def test_the_first_decision_sees_a_whole_window_each_frame_with_the_state_of_its_own_time() -> None:
    policy = _Recording()
    run_episode(policy, DriveConfig(route_m=10.0, time_limit_s=0.5), seed=3)
    first = policy.seen[0]
    assert len(first.frames) == 4 and (np.diff(first.t_ns) == 50_000_000).all()  # the camera ran before
    assert not np.isnan(first.corrected).any()
    assert len({tuple(row) for row in first.corrected}) == 4  # not the filter's newest state four times
