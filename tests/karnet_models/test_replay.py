"""The RL agent's replay buffer (experiment/replay.py): n-step returns of scaled rewards, against the sum
written out by hand."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from karnet_models.experiment.replay import ScaledReplayBuffer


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
