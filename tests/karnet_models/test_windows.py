"""The window dataset: what a window may contain, normalisation, labels, images and the batch order."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from karnet_data.errors import DatasetError
from karnet_data.format.dataset import open_dataset
from karnet_models.errors import WindowError
from karnet_models.windows import (
    FrameIndex,
    Normaliser,
    WindowBatches,
    WindowDataset,
    segments,
    window_starts,
)
from tests.karnet_models.tiny_dataset import EpisodeSpec


def _windows(path: Path, split: str, window: int = 4, **kwargs: object) -> WindowDataset:
    dataset = open_dataset(path)
    return WindowDataset(dataset, split, window=window, normaliser=Normaliser.from_dataset(dataset), **kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize(("split", "count"), [("train", 48), ("validation", 14), ("test", 13)])
def test_window_counts_of_the_tiny_dataset(tiny_dataset: Path, split: str, count: int) -> None:
    # train: ep-000 24 frames -> 21; ep-001 first 16 -> 13; ep-002 split by its gap into 10 + 10 -> 7 + 7
    assert len(_windows(tiny_dataset, split)) == count


@pytest.mark.parametrize("split", ["train", "validation", "test"])
def test_windows_never_cross_episodes_splits_or_gaps(tiny_dataset: Path, split: str) -> None:
    windows = _windows(tiny_dataset, split)
    index = windows.index
    for start in windows.starts:
        rows = slice(start, start + 4)
        assert len(set(index.episode_id[rows])) == 1
        assert set(index.split[rows]) == {split}
        episode = index.episode_id == index.episode_id[start]
        median = np.median(np.diff(index.t_ns[episode]))
        assert (np.diff(index.t_ns[rows]) <= 1.5 * median).all()


def test_a_split_change_inside_an_episode_ends_its_windows(tiny_dataset: Path) -> None:
    # ep-001 is train for its first 16 frames, then val: no window holds frames of both
    train, val = _windows(tiny_dataset, "train"), _windows(tiny_dataset, "validation")
    ep1 = np.flatnonzero(train.index.episode_id == "ep-001")
    assert [s - ep1[0] for s in train.starts if s in ep1] == list(range(13))
    assert [s - ep1[0] for s in val.starts if s in ep1] == list(range(16, 21))


@st.composite
def _episodes(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ids, times, splits = [], [], []
    for e in range(draw(st.integers(1, 4))):
        n = draw(st.integers(1, 15))
        steps = draw(st.lists(st.sampled_from([50, 50, 50, 51, 49, 200]), min_size=n, max_size=n))
        labels = draw(st.lists(st.sampled_from(["train", "validation", "test"]), min_size=1, max_size=3))
        cut = sorted(draw(st.lists(st.integers(0, n), min_size=len(labels) - 1, max_size=len(labels) - 1)))
        bounds = [0, *cut, n]
        ids += [f"e{e}"] * n
        times += list(np.cumsum(steps) * 1_000_000)
        for label, a, b in zip(labels, bounds[:-1], bounds[1:], strict=True):
            splits += [label] * (b - a)
    return np.array(ids, dtype=object), np.array(times, dtype=np.int64), np.array(splits, dtype=object)


@settings(max_examples=60, deadline=None)
@given(_episodes(), st.integers(1, 5))
def test_window_starts_are_exactly_the_clean_runs_of_t_frames(
    frames: tuple[np.ndarray, np.ndarray, np.ndarray], window: int
) -> None:
    episode_id, t_ns, split = frames
    starts = set(window_starts(segments(episode_id, t_ns, split, 1.5), window).tolist())
    for r in range(len(t_ns)):
        rows = list(range(r, min(r + window, len(t_ns))))
        ok = len(rows) == window and len(set(episode_id[rows])) == 1 and len(set(split[rows])) == 1
        if ok and window > 1:
            episode = episode_id == episode_id[r]
            median = np.median(np.diff(t_ns[episode]))
            ok = bool((np.diff(t_ns[rows]) <= 1.5 * median).all())
        assert (r in starts) == ok


def test_states_are_normalised_with_the_train_statistics(tiny_dataset: Path) -> None:
    windows = _windows(tiny_dataset, "validation")
    stats = json.loads((tiny_dataset / "meta/stats.json").read_text())["columns"]
    item = windows[3]
    row = int(windows.starts[3])
    for t in range(4):
        for i in range(4):
            c, p = stats[f"ekf_corrected[{i}]"], stats[f"ekf_predicted[{i}]"]
            raw_c, raw_p = windows.index.states[row + t, i], windows.index.states[row + t, 4 + i]
            assert float(item["state_c"][t, i]) == pytest.approx((raw_c - c["mean"]) / c["std"], rel=1e-5)
            assert float(item["state_p"][t, i]) == pytest.approx((raw_p - p["mean"]) / p["std"], rel=1e-5)


def test_train_states_are_centred_and_scaled(tiny_dataset: Path) -> None:
    windows = _windows(tiny_dataset, "train", window=1)
    states = windows.states[windows.index.split == "train"]
    np.testing.assert_allclose(states.mean(axis=0), 0.0, atol=1e-5)
    np.testing.assert_allclose(states.std(axis=0), 1.0, atol=1e-4)


def test_an_item_holds_the_frames_of_its_rows_and_the_label_of_its_last_frame(tiny_dataset: Path) -> None:
    windows = _windows(tiny_dataset, "test")
    item = windows[5]
    row = int(windows.starts[5])
    table = pq.read_table(tiny_dataset / "data/test/shard-00004.parquet")  # the test episode
    first = row - int(np.flatnonzero(windows.index.episode_id == "ep-004")[0])
    for t in range(4):
        image = cv2.imdecode(
            np.frombuffer(table["image"][first + t].as_py()["bytes"], np.uint8), cv2.IMREAD_UNCHANGED
        )
        np.testing.assert_array_equal(item["frames"][t, 0].numpy(), image)
    assert item["frames"].shape == (4, 1, 256, 256)
    assert int(item["label"]) == table["action_class"][first + 3].as_py()


def test_images_are_read_once_per_row_group_in_order(
    tiny_dataset: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    windows = _windows(tiny_dataset, "train", cache_row_groups=2)
    reads: list[tuple[int, int]] = []
    real = windows._read_group
    monkeypatch.setattr(windows, "_read_group", lambda s, g: reads.append((s, g)) or real(s, g))
    for i in range(len(windows)):
        windows[i]
    assert len(reads) == len(set(reads))  # sequential access: every row group decoded once
    assert len(windows._cache) <= 2


def test_without_images_items_carry_only_states_and_labels(tiny_dataset: Path) -> None:
    item = _windows(tiny_dataset, "train", images=False)[0]
    assert item["frames"].numel() == 0
    assert item["state_c"].shape == (4, 4)


def test_batches_are_a_function_of_seed_and_epoch(tiny_dataset: Path) -> None:
    groups = _windows(tiny_dataset, "train").groups()

    def epoch(seed: int, number: int, start: int = 0) -> list[list[int]]:
        batches = WindowBatches(groups, 4, seed=seed, shuffle=True, bucket=2)
        batches.set_epoch(number, start=start)
        return list(batches)

    assert epoch(1, 0) == epoch(1, 0)
    assert epoch(1, 0) != epoch(1, 1)
    assert epoch(1, 0) != epoch(2, 0)
    assert epoch(1, 3, start=5) == epoch(1, 3)[5:]  # a resumed epoch sees the batches it missed
    flat = [i for batch in epoch(1, 0) for i in batch]
    assert len(flat) == len(set(flat)) == (len(groups) // 4) * 4  # each window at most once; full batches


def test_shuffled_batches_stay_within_a_few_row_groups(tiny_dataset: Path) -> None:
    groups = _windows(tiny_dataset, "train").groups()
    batches = WindowBatches(groups, 4, seed=0, shuffle=True, bucket=2)
    assert all(len(set(groups[b])) <= 3 for b in batches)  # 2 groups a bucket, plus a bucket boundary


def test_evaluation_batches_keep_every_window_in_order(tiny_dataset: Path) -> None:
    groups = _windows(tiny_dataset, "validation").groups()
    batches = list(WindowBatches(groups, 4, seed=0, shuffle=False))
    assert [i for b in batches for i in b] == list(range(len(groups)))


def test_a_dataset_too_small_for_one_window_says_what_to_do(make_dataset: Callable[..., Path]) -> None:
    path = make_dataset(episodes=(EpisodeSpec("short", (("train", 3), ("validation", 3))),), image_size=32)
    windows = _windows(path, "train")
    assert len(windows) == 0
    with pytest.raises(
        WindowError, match=r"train split has 0 window\(s\) of 4 consecutive frames.*--episodes"
    ):
        windows.require(1, "training")


def test_unknown_split_and_non_increasing_time_are_errors(make_dataset: Callable[..., Path]) -> None:
    path = make_dataset(image_size=32)
    with pytest.raises(WindowError, match="unknown split 'dev'"):
        _windows(path, "dev")
    episode_id = np.array(["a", "a", "a"], dtype=object)
    with pytest.raises(DatasetError, match="episode a: t_ns is not strictly increasing"):
        segments(episode_id, np.array([0, 5, 5]), np.array(["train"] * 3, dtype=object), 1.5)


def test_frame_index_rejects_a_missing_shard(make_dataset: Callable[..., Path]) -> None:
    path = make_dataset(image_size=32)
    (path / "data/train/shard-00001.parquet").unlink()
    with pytest.raises(
        DatasetError, match=r"shard-00001\.parquet: listed in meta/manifest\.json but missing"
    ):
        FrameIndex(open_dataset(path))
