import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from karnet_data.config import from_dict, to_dict
from karnet_data.errors import ConfigError
from karnet_data.stages.recipe import IngestConfig
from karnet_data.stages.splits import TIME_BLOCKS, SplitConfig, plan_splits, time_block_splits
from karnet_data.stages.stats import Moments, merge_all


def test_many_episodes_split_by_episode_deterministically() -> None:
    ids = [f"e{i:02d}" for i in range(20)]
    plan = plan_splits(ids, SplitConfig())
    assert plan == plan_splits(ids, SplitConfig())
    assert (plan.count("train"), plan.count("val"), plan.count("test")) == (14, 3, 3)


def test_few_episodes_split_by_time_blocks() -> None:
    assert plan_splits(["a", "b", "c"], SplitConfig()) == [TIME_BLOCKS] * 3
    t = np.arange(100, dtype=np.int64)
    names = time_block_splits(t, (0, 99), SplitConfig())
    assert (names.count("train"), names.count("val"), names.count("test")) == (70, 15, 15)
    assert names[:70] == ["train"] * 70 and names[-15:] == ["test"] * 15


@given(st.integers(min_value=10, max_value=60))
def test_every_split_is_non_empty(n: int) -> None:
    plan = plan_splits([f"{i:03d}" for i in range(n)], SplitConfig())
    assert {"train", "val", "test"} <= set(plan)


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
