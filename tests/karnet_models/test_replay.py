"""The RL agent's replay buffer (experiment/replay.py): n-step returns of scaled rewards, against the sum
written out by hand."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces

from karnet_models.experiment.replay import ScaledReplayBuffer
from karnet_models.experiment.rl import _add, _cut_at_checkpoint


def _buffer(n_steps: int, scale: float) -> ScaledReplayBuffer:
    box = spaces.Box(-1.0, 1.0, (2,), np.float32)
    buffer = ScaledReplayBuffer(16, box, box, device="cpu", n_steps=n_steps, gamma=0.9, reward_scale=scale)
    rewards, dones = [1.0, 2.0, 4.0, 8.0, 16.0], [False, False, True, False, False]
    for i, (reward, done) in enumerate(zip(rewards, dones, strict=True)):
        obs = np.full((1, 2), i, np.float32)
        buffer.add(obs, obs + 1, np.zeros((1, 2), np.float32), np.array([reward]), np.array([done]), [{}])
    return buffer


def test_one_step_samples_are_the_rewards_scaled() -> None:
    samples = _buffer(1, 0.5)._get_samples(np.array([0, 1, 3]))
    np.testing.assert_allclose(samples.rewards.numpy().ravel(), [0.5, 1.0, 4.0])
    np.testing.assert_allclose(samples.discounts.numpy().ravel(), [0.9, 0.9, 0.9])


def test_n_step_returns_stop_at_the_episode_end_and_discount_what_they_bootstrap() -> None:
    samples = _buffer(3, 0.01)._get_samples(np.array([0, 1, 3]))
    returns = [
        0.01 * (1 + 0.9 * 2 + 0.81 * 4),  # three steps, the third ends the episode
        0.01 * (2 + 0.9 * 4),  # the episode ends after two
        0.01 * (8 + 0.9 * 16),  # the buffer's last transition: it stops there
    ]
    np.testing.assert_allclose(samples.rewards.numpy().ravel(), returns, rtol=1e-6)
    np.testing.assert_allclose(samples.dones.numpy().ravel(), [1.0, 1.0, 0.0])  # a real end: no bootstrap
    np.testing.assert_allclose(samples.discounts.numpy().ravel(), [0.9**3, 0.9**2, 0.9**2], rtol=1e-6)


def test_transitions_added_by_hand_stay_one_step_pieces_across_the_environment_columns() -> None:
    """The imitation drive's consecutive steps fill the columns of one buffer row (2 environments here):
    no n-step return may chain them, and a real end is still an end."""
    box = spaces.Box(-1.0, 1.0, (2,), np.float32)
    buffer = ScaledReplayBuffer(8, box, box, device="cpu", n_envs=2, n_steps=3, gamma=0.5)
    step = [(np.full(2, t, np.float32), np.full(2, t + 1, np.float32), np.zeros(2, np.float32), float(t),
             t == 4, {}) for t in range(6)]  # fmt: skip
    for first in range(0, 6, 2):
        _add(buffer, step[first : first + 2])
    returns, next_obs, dones, discounts = [], [], [], []
    for row in range(3):
        for column in range(2):
            with pytest.MonkeyPatch.context() as patch:
                patch.setattr(np.random, "randint", lambda *a, size, column=column: np.full(size, column))
                samples = buffer._get_samples(np.array([row]))
            returns.append(float(samples.rewards))
            next_obs.append(float(samples.next_observations[0, 0]))
            dones.append(float(samples.dones))
            discounts.append(float(samples.discounts))
    assert returns == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]  # each its own reward
    assert next_obs == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]  # bootstrapped from its own next observation
    assert dones == [0.0, 0.0, 0.0, 0.0, 1.0, 0.0]  # t = 4 ended its episode
    assert discounts == [0.5] * 6


def test_a_resumed_buffer_ends_the_checkpoint_s_last_transitions() -> None:
    buffer = _buffer(3, 1.0)  # five transitions, the third a real end
    _cut_at_checkpoint(buffer)
    assert buffer.dones[4, 0] and buffer.timeouts[4, 0]  # cut by a "time limit": bootstrapped, not chained
    assert buffer.dones[2, 0] and not buffer.timeouts[2, 0]  # the real end untouched
