"""`karnet dagger` end to end on tiny data: behaviour cloning, one DAgger round, its dataset and scores."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_data.errors import ConfigError
from karnet_data.format.dataset import open_dataset

TINY = ["--rounds", "1", "--episodes", "1", "--eval-episodes", "1", "--route-m", "20", "--time-limit-s", "3",
        "--max-steps", "2", "--batch-size", "4", "--device", "cpu"]  # fmt: skip


def test_dagger_trains_a_round_on_its_own_drives_and_scores_each_round(tmp_path: Path) -> None:
    import torch

    from tests.karnet_models.test_dagger import tiny_base
    from tests.karnet_models.test_waypoints import tiny_waypoint_run

    torch.set_num_threads(1)
    base = tiny_base(tmp_path)
    tiny_waypoint_run(base, tmp_path)
    out = tmp_path / "dagger"
    result = CliRunner().invoke(
        app, ["dagger", "--karnet", str(tmp_path / "karnet"), "--out", str(out), *TINY, "--json"]
    )
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report == json.loads((out / "dagger.json").read_text()) | {"wall_time_s": report["wall_time_s"]}
    zero, one = report["rounds"]
    assert (zero["round"], zero["expert_share"], zero["dataset"]) == (0, 1.0, str(base))
    assert (one["expert_share"], one["logs"]) == (0.5, ["round-01-drive-000.parquet"])
    assert one["frames"] == zero["frames"] + one["log_frames"]  # the base episodes and the drive
    assert open_dataset(out / "dataset-r01").version_id == one["version_id"]
    assert one["minus_cloning"]["difference"] == one["route_completion"] - zero["route_completion"]
    assert len(report["eval_seeds"]) == 1
    for r in (zero, one):
        low, high = r["route_completion_ci"]
        assert low <= r["route_completion"] <= high and len(r["records"]) == 1
    assert (out / "waypoints-r00" / "best.pt").is_file() and (out / "waypoints-r01" / "best.pt").is_file()


def test_dagger_needs_a_simulator_dataset(tmp_path: Path) -> None:
    from tests.karnet_models.test_waypoints import tiny_waypoint_run
    from tests.karnet_models.tiny_dataset import EpisodeSpec, write_tiny_dataset

    data = write_tiny_dataset(
        tmp_path / "data", (EpisodeSpec("ep-000", (("train", 40),)),), image_size=32, targets=True
    )
    tiny_waypoint_run(data, tmp_path, steps=1)
    result = CliRunner().invoke(
        app, ["dagger", "--karnet", str(tmp_path / "karnet"), "--out", str(tmp_path / "o"), *TINY]
    )
    assert result.exit_code == 1
    assert "DAgger needs a dataset of `karnet ingest highway`" in result.output


def test_dagger_refuses_a_folder_it_did_not_write(tmp_path: Path) -> None:
    from karnet_models.experiment.dagger import claim

    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "logs").mkdir()  # someone's own logs: never removed
    with pytest.raises(ConfigError, match=r"mine: exists and is not a `karnet dagger` folder"):
        claim(tmp_path / "mine")
    claim(tmp_path / "new")
    claim(tmp_path / "new")  # a rerun into its own folder
    assert (tmp_path / "mine" / "logs").is_dir()


def test_the_rounds_between_cloning_and_the_last_can_be_scored_on_fewer_episodes(tmp_path: Path) -> None:
    import torch

    from tests.karnet_models.test_dagger import tiny_base
    from tests.karnet_models.test_waypoints import tiny_waypoint_run

    torch.set_num_threads(1)
    tiny_waypoint_run(tiny_base(tmp_path), tmp_path)
    fewer = ["--rounds", "2", "--eval-episodes", "2", "--round-eval-episodes", "1"]
    result = CliRunner().invoke(
        app, ["dagger", "--karnet", str(tmp_path / "karnet"), "--out", str(tmp_path / "d"), *TINY, *fewer]
    )
    assert result.exit_code == 0, result.output
    rounds = json.loads((tmp_path / "d" / "dagger.json").read_text())["rounds"]
    assert [len(r["records"]) for r in rounds] == [2, 1, 2]  # cloning and the last round drive all
    assert rounds[1]["records"][0]["seed"] == rounds[0]["records"][0]["seed"]
    zero, one = rounds[0]["records"][0], rounds[1]["records"][0]
    assert rounds[1]["minus_cloning"]["difference"] == one["route_completion"] - zero["route_completion"]


def test_round_eval_episodes_beyond_the_evaluation_is_refused() -> None:
    from karnet_models.experiment.profiles import DaggerConfig

    with pytest.raises(ConfigError, match=r"round_eval_episodes must be in 1..eval_episodes \(2\), got 3"):
        DaggerConfig(eval_episodes=2, round_eval_episodes=3)
    assert [DaggerConfig(rounds=3, round_eval_episodes=4).scored_episodes(r) for r in range(4)] == [
        10,
        4,
        4,
        10,
    ]
    from karnet_models.experiment.profiles import DriveExperimentConfig

    with pytest.raises(ConfigError, match=r"dagger.round_eval_episodes must be <= episodes \(5\), got 6"):
        DriveExperimentConfig(episodes=5, dagger=DaggerConfig(round_eval_episodes=6))
