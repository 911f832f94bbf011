"""The model policy's state features: online, the dataset's own ego computation (stages.ego)."""

from __future__ import annotations

from typing import Any

import numpy as np

from karnet_data.stages.ego import ego_states
from karnet_models.driving.policy import states_of
from karnet_models.experiment.closed_loop.environment import DriveConfig, run_episode
from karnet_models.experiment.closed_loop.policies import Observation, StraightPolicy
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


def test_ego_states_of_each_window_are_those_of_the_whole_drive_as_the_dataset_computes_them() -> None:
    seen = _episode()
    assert len(seen) >= 30 and all(obs.gyro_usable for obs in seen)
    t = np.array([obs.t_ns[-1] for obs in seen])
    whole = ego_states(
        t,
        np.array([obs.corrected[-1] for obs in seen]),
        np.array([obs.predicted[-1] for obs in seen]),
        np.array([obs.imu[-1] for obs in seen]),
        gyro_usable=True,
    )  # what stages.drive computes over an episode's frames
    for k, obs in enumerate(seen[3:], start=3):
        corrected, predicted = states_of(obs, StateForm.EGO)  # the window of frames k-3 .. k
        np.testing.assert_allclose(corrected, whole[0][k - 3 : k + 1], rtol=0, atol=1e-12)
        np.testing.assert_allclose(predicted, whole[1][k - 3 : k + 1], rtol=0, atol=1e-12)
    speeds = np.array([obs.speed_mps for obs in seen])
    assert np.abs(whole[0][:, 0] - speeds).max() < 0.5  # the EKF's speed against the CAN speed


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
