"""Deterministic 70/15/15 splits: by episode when there are enough, else by time blocks per episode.

Long real drives are few, so splitting by episode would leave a split empty; then each episode is cut
into contiguous blocks by time (first 70 % train, next 15 % validation, last 15 % test).

By episode, the assignment is stratified by action class (method "stratified", the default) so that
validation and test hold the classes the data has, not just the common ones. It needs every episode's class
histogram, so it runs after the episodes are processed: they are written as train first
(`PROVISIONAL`) and the few that move to validation or test are relabelled (`stages.drive.assign_splits`).
The greedy rule, from the rarest class (by total frames) to the commonest:
  for test, then validation: if the split lacks the class, is below its frame target, and at least two
  unassigned episodes hold the class (so train keeps one), it takes the unassigned episode with the
  largest share of the class (ties: the seeded order below);
then test and validation are filled to their frame targets (fraction x all frames) in a fixed order, a seeded
permutation of the sorted episode ids; the rest is train. Train always keeps an episode, and validation
and test get one each from 3 episodes up. The result depends only on (seed, ids, histograms), never on
the number of workers. Method "random" is the plain seeded shuffle by episode count (the earlier one).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from karnet_data.errors import ConfigError
from karnet_data.format.schema import SPLITS
from karnet_data.records import Int64Array

TIME_BLOCKS = "time_blocks"
PROVISIONAL = "train"  # what an episode is written as before the episode splits are assigned
SplitMethod = Literal["stratified", "random"]


@dataclass(frozen=True, kw_only=True)
class SplitConfig:
    fractions: tuple[float, float, float] = (0.70, 0.15, 0.15)
    seed: int = 0  # orders the episodes (ties and filling), or shuffles them (method "random")
    min_episodes_for_episode_split: int = 10
    method: SplitMethod = "stratified"  # how episodes are assigned (module docstring)

    def __post_init__(self) -> None:
        if any(f < 0 for f in self.fractions) or abs(sum(self.fractions) - 1.0) > 1e-9:
            raise ConfigError(f"split fractions must be >= 0 and sum to 1, got {self.fractions}")
        if self.min_episodes_for_episode_split < 3:
            raise ConfigError("min_episodes_for_episode_split must be >= 3 so every split gets an episode")
        if self.method not in ("stratified", "random"):
            raise ConfigError(f"split method must be 'stratified' or 'random', got {self.method!r}")


def split_method(episodes: int, config: SplitConfig) -> str:
    """What info.json records: "time_blocks", "episodes_stratified" or "episodes_random"."""
    if episodes < config.min_episodes_for_episode_split:
        return TIME_BLOCKS
    return f"episodes_{config.method}"


def plan_splits(drive_ids: list[str], config: SplitConfig, train_only: Sequence[bool] = ()) -> list[str]:
    """Per drive (in the given sorted order): TIME_BLOCKS, or PROVISIONAL until `assign_episodes`.

    A drive marked `train_only` (a DAgger round's recorded drive) is written as train and takes no part:
    the method is chosen, and the others split, as if it were absent, so the base episodes keep the
    splits of the base dataset and no learner's drive reaches validation or test."""
    only = list(train_only) or [False] * len(drive_ids)
    split = sum(not t for t in only)
    plan = TIME_BLOCKS if split_method(split, config) == TIME_BLOCKS else PROVISIONAL
    return [PROVISIONAL if t else plan for t in only]


def assign_episodes(histograms: Sequence[Sequence[int]], config: SplitConfig) -> list[str]:
    """A split name per episode (sorted id order) from each episode's frames per action class."""
    counts = np.asarray(histograms, dtype=np.int64).reshape(len(histograms), -1)
    order = np.random.default_rng(config.seed).permutation(len(counts))
    if config.method == "random":
        return _shuffled(order, config)
    frames = counts.sum(axis=1)
    targets = {s: f * float(frames.sum()) for s, f in zip(SPLITS, config.fractions, strict=True)}
    rank = np.empty(len(counts), dtype=np.int64)
    rank[order] = np.arange(len(counts))
    plan = [""] * len(counts)
    for c in _rarest_first(counts):
        for split in ("test", "validation"):
            _give_class(plan, split, c, counts, frames, targets[split], rank)
    for split in ("test", "validation"):
        _fill(plan, split, frames, targets[split], order)
    return [name or "train" for name in plan]


def _shuffled(order: np.ndarray, config: SplitConfig) -> list[str]:
    n = len(order)
    n_val = max(1, round(n * config.fractions[1]))
    n_test = max(1, round(n * config.fractions[2]))
    names = ["train"] * (n - n_val - n_test) + ["validation"] * n_val + ["test"] * n_test
    plan = [""] * n
    for slot, episode in enumerate(order):
        plan[int(episode)] = names[slot]
    return plan


def _rarest_first(counts: np.ndarray) -> list[int]:
    totals = counts.sum(axis=0)
    return sorted((c for c in range(counts.shape[1]) if totals[c] > 0), key=lambda c: (int(totals[c]), c))


def _split_frames(plan: list[str], split: str, frames: np.ndarray) -> int:
    return int(sum(frames[i] for i, name in enumerate(plan) if name == split))


def _give_class(
    plan: list[str],
    split: str,
    c: int,
    counts: np.ndarray,
    frames: np.ndarray,
    target: float,
    rank: np.ndarray,
) -> None:
    """Give `split` the unassigned episode with the largest share of class c, if it lacks c."""
    if any(name == split and counts[i, c] > 0 for i, name in enumerate(plan)):
        return
    if _split_frames(plan, split, frames) >= target:
        return
    holders = [i for i, name in enumerate(plan) if not name and counts[i, c] > 0]
    if len(holders) < 2 or plan.count("") <= _reserve(plan, split):  # the last holder stays for train
        return
    best = max(holders, key=lambda i: (counts[i, c] / frames[i], -rank[i]))
    plan[best] = split


def _reserve(plan: list[str], split: str) -> int:
    """Unassigned episodes `split` must leave: one for train, one more for validation while it has none."""
    return 1 + int(split == "test" and "validation" not in plan)


def _fill(plan: list[str], split: str, frames: np.ndarray, target: float, order: np.ndarray) -> None:
    """Add unassigned episodes in `order` while the split is below its target and adding one does not
    overshoot by more than it undershoots; a split never stays empty, train keeps one episode."""
    total = _split_frames(plan, split, frames)
    for i in (int(e) for e in order):
        if total >= target or plan.count("") <= _reserve(plan, split):
            return
        if plan[i]:
            continue
        if total == 0 or total + frames[i] - target <= target - total:
            plan[i] = split
            total += int(frames[i])


def time_block_splits(t_ns: Int64Array, span_ns: tuple[int, int], config: SplitConfig) -> list[str]:
    """Split names for frames by where their stamp falls in the drive's camera time span."""
    start, end = span_ns
    duration = max(end - start, 1)
    cut_val = start + duration * config.fractions[0]
    cut_test = start + duration * (config.fractions[0] + config.fractions[1])
    codes = np.where(t_ns < cut_val, 0, np.where(t_ns < cut_test, 1, 2))
    return [SPLITS[c] for c in codes]
