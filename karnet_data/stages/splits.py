"""Deterministic 70/15/15 splits: by episode when there are enough, else by time blocks per episode.

Long real drives are few, so splitting by episode would leave a split empty; then each episode is cut
into contiguous blocks by time (first 70 % train, next 15 % val, last 15 % test).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from karnet_data.errors import ConfigError
from karnet_data.format.schema import SPLITS
from karnet_data.records import Int64Array

TIME_BLOCKS = "time_blocks"


@dataclass(frozen=True, kw_only=True)
class SplitConfig:
    fractions: tuple[float, float, float] = (0.70, 0.15, 0.15)
    seed: int = 0  # shuffles which episodes go to which split
    min_episodes_for_episode_split: int = 10

    def __post_init__(self) -> None:
        if any(f < 0 for f in self.fractions) or abs(sum(self.fractions) - 1.0) > 1e-9:
            raise ConfigError(f"split fractions must be >= 0 and sum to 1, got {self.fractions}")
        if self.min_episodes_for_episode_split < 3:
            raise ConfigError("min_episodes_for_episode_split must be >= 3 so every split gets an episode")


def plan_splits(drive_ids: list[str], config: SplitConfig) -> list[str]:
    """Per drive (in the given sorted order): a split name, or TIME_BLOCKS."""
    n = len(drive_ids)
    if n < config.min_episodes_for_episode_split:
        return [TIME_BLOCKS] * n
    n_val = max(1, round(n * config.fractions[1]))
    n_test = max(1, round(n * config.fractions[2]))
    n_train = n - n_val - n_test
    names = ["train"] * n_train + ["val"] * n_val + ["test"] * n_test
    order = np.random.default_rng(config.seed).permutation(n)
    plan = [""] * n
    for slot, drive in enumerate(order):
        plan[int(drive)] = names[slot]
    return plan


def time_block_splits(t_ns: Int64Array, span_ns: tuple[int, int], config: SplitConfig) -> list[str]:
    """Split names for frames by where their stamp falls in the drive's camera time span."""
    start, end = span_ns
    duration = max(end - start, 1)
    cut_val = start + duration * config.fractions[0]
    cut_test = start + duration * (config.fractions[0] + config.fractions[1])
    codes = np.where(t_ns < cut_val, 0, np.where(t_ns < cut_test, 1, 2))
    return [SPLITS[c] for c in codes]
