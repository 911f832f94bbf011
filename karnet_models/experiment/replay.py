"""The RL agent's replay buffer with its rewards scaled and n-step returns (Stable-Baselines3's own
NStepReplayBuffer underneath). Its own module because it subclasses SB3, which only the `rl` extra
installs; experiment.rl imports it when an agent is made, and a saved replay.pkl names it.

Why scale: the paper's reward is ~1-10 per step with -200 / -40 events, so the critic's targets are
returns of several hundred, which an MLP critic at lr 1e-4 reaches only after thousands of updates;
until then its gradient with respect to the action, all the actor follows, is noise. Scaling the
rewards the critic learns from (not the ones logged or reported) by ~0.01 puts the targets near 1.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from stable_baselines3.common.buffers import NStepReplayBuffer


class ScaledReplayBuffer(NStepReplayBuffer):
    """NStepReplayBuffer (n_steps = 1 is the one-step return) whose sampled rewards are x reward_scale."""

    def __init__(self, *args: Any, reward_scale: float = 1.0, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.reward_scale = reward_scale

    def _normalize_reward(  # type: ignore[override]  # SB3 declares it static; the scale is the instance's
        self, reward: npt.NDArray[np.float32], env: Any = None
    ) -> npt.NDArray[np.float32]:
        # SB3's hook on every sampled reward, before the n-step sum (a sum of scaled rewards is linear)
        return np.asarray(super()._normalize_reward(reward, env) * self.reward_scale, np.float32)
