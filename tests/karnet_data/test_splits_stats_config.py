from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given
from hypothesis import strategies as st

from karnet_data.build.pipeline import build_dataset
from karnet_data.config import from_dict, to_dict
from karnet_data.errors import ConfigError
from karnet_data.format.dataset import open_dataset
from karnet_data.format.schema import SPLITS
from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource
from karnet_data.stages.recipe import IngestConfig
from karnet_data.stages.splits import (
    PROVISIONAL,
    TIME_BLOCKS,
    SplitConfig,
    assign_episodes,
    plan_splits,
    split_method,
    time_block_splits,
)
from karnet_data.stages.stats import Moments, merge_all


def rare_class_histograms() -> list[list[int]]:
    """12 episodes of 300 frames: classes 0-5 and 7 everywhere, class 6 in 3 episodes, class 8 in 2,
    all of them episodes that the plain shuffle (seed 0) puts in train or val."""
    histograms = [[40, 40, 40, 40, 40, 40, 0, 60, 0] for _ in range(12)]
    for episode in (2, 5, 9):
        histograms[episode][6], histograms[episode][7] = 20, 40
    for episode in (0, 4):
        histograms[episode][8], histograms[episode][7] = 30, 30
    return histograms


def classes_of(plan: list[str], histograms: list[list[int]], split: str) -> set[int]:
    return {c for e, name in enumerate(plan) if name == split for c, n in enumerate(histograms[e]) if n}


def test_many_episodes_are_planned_by_episode_and_few_by_time_blocks() -> None:
    ids = [f"e{i:02d}" for i in range(20)]
    assert plan_splits(ids, SplitConfig()) == [PROVISIONAL] * 20
    assert split_method(20, SplitConfig()) == "episodes_stratified"
    assert split_method(20, SplitConfig(method="random")) == "episodes_random"
    assert split_method(9, SplitConfig()) == TIME_BLOCKS


def test_the_plain_shuffle_keeps_its_episode_counts() -> None:
    plan = assign_episodes([[100]] * 20, SplitConfig(method="random"))
    assert (plan.count("train"), plan.count("validation"), plan.count("test")) == (14, 3, 3)


def test_the_plain_shuffle_leaves_rare_classes_out_of_test_and_the_stratified_one_does_not() -> None:
    histograms = rare_class_histograms()
    shuffled = assign_episodes(histograms, SplitConfig(method="random"))
    assert classes_of(shuffled, histograms, "test") == {0, 1, 2, 3, 4, 5, 7}
    plan = assign_episodes(histograms, SplitConfig())
    assert classes_of(plan, histograms, "test") == set(range(9))
    assert classes_of(plan, histograms, "train") == set(range(9))
    assert classes_of(plan, histograms, "validation") == set(range(8))  # class 8's last holder stays in train
    assert (plan.count("train"), plan.count("validation"), plan.count("test")) == (8, 2, 2)
    # seeded order 9 2 7 4 5 11 0 3 6 10 8 1: class 6 (rarest, tie by index) -> test 9, val 2;
    # class 8 -> test 4 (its tie with 0 by that order); val is then filled with 7
    assert plan == ["train", "train", "validation", "train", "test", "train", "train", "validation", "train", "test",
                    "train", "train"]  # fmt: skip


def test_the_stratified_assignment_is_deterministic_and_follows_the_seed() -> None:
    histograms = rare_class_histograms()
    plans = {tuple(assign_episodes(histograms, SplitConfig(seed=s))) for s in range(6)}
    assert assign_episodes(histograms, SplitConfig()) == assign_episodes(histograms, SplitConfig())
    assert len(plans) > 1
    assert all(classes_of(list(p), histograms, "test") == set(range(9)) for p in plans)


def test_the_stratified_assignment_fills_to_the_frame_targets() -> None:
    frames = [100, 900, 150, 80, 400, 60, 300, 700, 120, 250]  # 3060 frames: 459 each for val and test
    plan = assign_episodes([[n] for n in frames], SplitConfig())
    share = {s: sum(n for n, name in zip(frames, plan, strict=True) if name == s) / 3060 for s in SPLITS}
    assert share["validation"] == pytest.approx(0.15, abs=0.06) and share["test"] == pytest.approx(
        0.15, abs=0.06
    )


def test_few_episodes_split_by_time_blocks() -> None:
    assert plan_splits(["a", "b", "c"], SplitConfig()) == [TIME_BLOCKS] * 3
    t = np.arange(100, dtype=np.int64)
    names = time_block_splits(t, (0, 99), SplitConfig())
    assert (names.count("train"), names.count("validation"), names.count("test")) == (70, 15, 15)
    assert names[:70] == ["train"] * 70 and names[-15:] == ["test"] * 15


@given(
    st.lists(st.lists(st.integers(0, 50), min_size=9, max_size=9).filter(any), min_size=3, max_size=40),
    st.sampled_from(["stratified", "random"]),
)
def test_every_split_is_non_empty(histograms: list[list[int]], method: str) -> None:
    plan = assign_episodes(histograms, SplitConfig(method=method))  # type: ignore[arg-type]
    assert len(plan) == len(histograms) and {"train", "validation", "test"} == set(plan)


def test_an_unknown_split_method_is_named() -> None:
    with pytest.raises(ConfigError, match="'shuffle'"):
        SplitConfig(method="shuffle")  # type: ignore[arg-type]


def test_split_fractions_must_sum_to_one() -> None:
    with pytest.raises(ConfigError, match="sum to 1"):
        SplitConfig(fractions=(0.5, 0.2, 0.2))


@given(st.lists(st.lists(st.floats(-1e3, 1e3), min_size=0, max_size=30), min_size=1, max_size=6))
def test_merged_moments_equal_the_moments_of_all_values(chunks: list[list[float]]) -> None:
    merged = merge_all([{"x": Moments.of(np.array(c, dtype=np.float64))} for c in chunks])["x"]
    everything = np.array([v for c in chunks for v in c], dtype=np.float64)
    whole = Moments.of(everything)
    assert merged.count == whole.count
    if whole.count:
        assert merged.mean == pytest.approx(whole.mean, abs=1e-9)
        assert merged.m2 == pytest.approx(whole.m2, rel=1e-9, abs=1e-6)
        assert (merged.min, merged.max) == (whole.min, whole.max)


def test_ingest_config_round_trips_through_json_values() -> None:
    config = IngestConfig()
    assert from_dict(IngestConfig, to_dict(config)) == config


def test_unknown_config_key_is_named() -> None:
    data = to_dict(IngestConfig())
    data["split"]["colour"] = 1
    with pytest.raises(ConfigError, match=r"config.split: unknown key\(s\) \['colour'\]"):
        from_dict(IngestConfig, data)


def files_of(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_build_split_by_episode_relabels_shards_the_same_whatever_the_workers(tmp_path: Path) -> None:
    config = IngestConfig(split=SplitConfig(min_episodes_for_episode_split=3))
    source = HighwaySource(HighwayConfig(episodes=3, steps=24))
    build_dataset(source, config, tmp_path / "one")
    build_dataset(source, config, tmp_path / "two", workers=2)
    ds = open_dataset(tmp_path / "one")
    assert ds.info.split_method == "episodes_stratified"
    splits = [set(pq.read_table(p, columns=["split"])["split"].to_pylist()) for p in ds.shard_paths()]
    assert sorted(s.pop() for s in splits if len(s) == 1) == ["test", "train", "validation"]  # one per shard
    assert ds.column_stats("speed_mps").count == ds.info.splits["train"].frames
    assert sum(ds.info.class_histogram["test"]) == ds.info.splits["test"].frames > 0
    assert files_of(tmp_path / "one") == files_of(tmp_path / "two")
