"""`min_trainable_steps`: the fewest frames per episode that leave every split one training window."""

from __future__ import annotations

import numpy as np
import pytest

from karnet_data.format.schema import SPLITS
from karnet_data.sources.highway.rollout import WINDOW_FRAMES, HighwayConfig, min_trainable_steps
from karnet_data.stages.splits import SplitConfig, time_block_splits


@pytest.mark.parametrize(("episodes", "minimum"), [(1, 31), (3, 31), (12, WINDOW_FRAMES)])
def test_the_minimum_is_one_window_per_split(episodes: int, minimum: int) -> None:
    assert min_trainable_steps(HighwayConfig(episodes=episodes, steps=1), SplitConfig()) == minimum


def test_one_step_fewer_leaves_a_time_block_split_without_a_window() -> None:
    minimum = min_trainable_steps(HighwayConfig(episodes=1), SplitConfig())
    for steps, enough in ((minimum, True), (minimum - 1, False)):
        t_ns = np.arange(steps, dtype=np.int64) * 50_000_000
        names = time_block_splits(t_ns, (0, int(t_ns[-1])), SplitConfig())
        assert all(names.count(s) >= WINDOW_FRAMES for s in SPLITS) is enough
