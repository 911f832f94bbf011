"""DAgger's pieces: drives logged with the expert's labels, the aggregate dataset they make, its rebuild."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_data.build.pipeline import build_dataset
from karnet_data.errors import ConfigError
from karnet_data.format.dataset import open_dataset
from karnet_data.sources.highway.dagger import DaggerSource
from karnet_data.sources.highway.drive_log import DriveLog, write_drive_log
from karnet_data.sources.highway.rollout import (
    HighwayConfig,
    HighwaySource,
    highway_ingest_config,
    recipe_seeds,
)
from karnet_data.stages.splits import PROVISIONAL, TIME_BLOCKS, SplitConfig, plan_splits
from karnet_models.experiment.closed_loop.environment import DriveConfig, logged_episode
from karnet_models.experiment.closed_loop.episodes import train_seeds
from karnet_models.experiment.closed_loop.policies import StraightPolicy
from karnet_models.experiment.dagger import round_seeds

BASE = HighwayConfig(episodes=3, steps=30, image_px=32)
SHORT = dataclasses.replace(DriveConfig(highway=BASE), route_m=20.0, time_limit_s=3.0)


def tiny_base(root: Path) -> Path:
    """A 3 x 30-frame highway dataset at 32 px: DAgger's round 0."""
    build_dataset(HighwaySource(BASE), highway_ingest_config(), root / "data")
    return root / "data"


def _drive(share: float, seed: int = 11) -> DriveLog:
    return logged_episode(StraightPolicy(), SHORT, seed, expert_share=share, lineage={"round": 1})[1]


def test_a_logged_drive_executes_the_policy_and_labels_with_the_expert() -> None:
    log = _drive(0.0)
    handover = round(BASE.warmup_s * BASE.sim_hz)
    executed, labels = log.state[handover:, 4], log.decisions[handover:, 0]
    assert np.all(executed == 0.0)  # the straight policy held the wheel ...
    assert np.abs(labels).max() > 1e-4  # ... while the expert, asked from each state, steered
    assert len(log.frames) == len(log.plans) == len(log.frame_steps) > 5
    assert log.frame_steps[0] == handover and np.all(
        np.diff(log.frame_steps) == BASE.sim_hz // BASE.camera_hz
    )
    assert log.lineage["round"] == 1 and log.lineage["expert_share"] == 0.0
    assert log.lineage["highway"]["image_px"] == 32


def test_with_expert_share_one_the_expert_drives_every_decision() -> None:
    log = _drive(1.0)
    handover = round(BASE.warmup_s * BASE.sim_hz)
    np.testing.assert_array_equal(log.state[handover:, 4], log.decisions[handover:, 0])


def test_a_logged_drive_is_the_same_for_the_same_seed(tmp_path: Path) -> None:
    write_drive_log(_drive(0.5), tmp_path / "a.parquet")
    write_drive_log(_drive(0.5), tmp_path / "b.parquet")
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()


def test_round_seeds_are_their_own_stream() -> None:
    first, second = round_seeds(0, 1, 4), round_seeds(0, 2, 4)
    assert len(set(first) | set(second)) == 8 and first == round_seeds(0, 1, 4)
    assert not set(first) & set(recipe_seeds(HighwayConfig()))


@pytest.fixture(scope="module")
def dagger_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("dagger")
    (root / "logs").mkdir()
    write_drive_log(_drive(0.0), root / "logs" / "round-01-drive-000.parquet")
    source = DaggerSource.of(BASE, [root / "logs" / "round-01-drive-000.parquet"])
    build_dataset(source, highway_ingest_config(), root / "dataset-r01")
    return root / "dataset-r01"


def test_the_aggregate_holds_the_base_episodes_and_the_logged_drive(dagger_data: Path) -> None:
    ds = open_dataset(dagger_data)
    ids = [row.episode_id for row in ds.episode_rows()]
    assert ids == ["racetrack-s0-e0000", "racetrack-s0-e0001", "racetrack-s0-e0002", "racetrack-s0-r01-e0000"]
    logged = ds.recipe.source["files"][0]
    assert (logged["round"], logged["seed"], logged["name"]) == (1, 11, "round-01-drive-000.parquet")
    assert train_seeds(ds) == [*recipe_seeds(BASE), 11]  # evaluation seeds are checked against all


def test_the_logged_drive_trains_and_the_base_episodes_keep_their_splits(
    dagger_data: Path, tmp_path: Path
) -> None:
    """A learner's drive is training data only; the base episodes split as in the base dataset, so every
    round validates and tests on the same frames (3 episodes: time blocks, as the base's)."""
    rows = {row.episode_id: dict(row.split_frames) for row in open_dataset(dagger_data).episode_rows()}
    logged = rows.pop("racetrack-s0-r01-e0000")
    assert logged["train"] > 0 and logged["validation"] == logged["test"] == 0
    base = {
        row.episode_id: dict(row.split_frames) for row in open_dataset(tiny_base(tmp_path)).episode_rows()
    }
    assert rows == base
    assert open_dataset(dagger_data).info.split_method == "time_blocks"


def test_train_only_drives_take_no_part_in_the_episode_split() -> None:
    config = SplitConfig(min_episodes_for_episode_split=3)
    ids = [f"e{i}" for i in range(4)]
    assert plan_splits(ids[:2], config) == [TIME_BLOCKS, TIME_BLOCKS]  # 2 episodes: too few
    # the same 2 beside 2 train-only drives: still too few to split by episode; the drives are train
    assert plan_splits(ids, config, [False, True, False, True]) == [TIME_BLOCKS, PROVISIONAL, TIME_BLOCKS,
                                                                    PROVISIONAL]  # fmt: skip


def test_the_aggregate_verifies_and_rebuilds_from_its_logs(dagger_data: Path) -> None:
    verify = CliRunner().invoke(app, ["dataset", "verify", str(dagger_data)])
    assert verify.exit_code == 0, verify.output
    rebuilt = CliRunner().invoke(app, ["dataset", "rebuild", str(dagger_data), "--check"])
    assert rebuilt.exit_code == 0, rebuilt.output  # the logs found beside it, in ../logs
    assert "gives the recorded version id" in rebuilt.output


def test_a_log_recorded_with_another_camera_is_refused(tmp_path: Path) -> None:
    other = dataclasses.replace(SHORT, highway=dataclasses.replace(BASE, image_px=48))
    log = logged_episode(StraightPolicy(), other, 3, expert_share=0.0, lineage={"round": 1})[1]
    write_drive_log(log, tmp_path / "wide.parquet")
    with pytest.raises(
        ConfigError, match=r"wide.parquet: recorded with other image_px than the base dataset"
    ):
        DaggerSource.of(BASE, [tmp_path / "wide.parquet"])


def test_the_best_and_the_worst_episode_are_recorded_again(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    from karnet_models.experiment.closed_loop.episodes import drive_episodes, record_extremes

    results = drive_episodes(StraightPolicy(), SHORT, [3, 4])
    record_extremes(StraightPolicy(), SHORT, results, tmp_path / "straight")
    assert sorted(p.name for p in (tmp_path / "straight").iterdir()) == ["best.mcap", "worst.mcap"]
    with (tmp_path / "straight" / "best.mcap").open("rb") as f:
        frames = sum(1 for _ in make_reader(f).iter_messages(topics=["/camera/front"]))
    best = max(results, key=lambda r: (r.route_completion, r.seed))
    assert frames == len(best.path)  # one frame per decision of that episode
