"""`karnet eval-drive` end to end: short closed-loop episodes, deterministic per seed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_models.windows import StateForm

SHORT = ["--episodes", "1", "--seed", "5", "--route-m", "20", "--time-limit-s", "4", "--json"]


def test_eval_drive_straight_is_deterministic_and_reports_every_metric() -> None:
    runs = [CliRunner().invoke(app, ["eval-drive", "--policy", "straight", *SHORT]) for _ in range(2)]
    assert all(r.exit_code == 0 for r in runs), runs[0].output
    first, second = (json.loads(r.stdout.strip().splitlines()[-1]) for r in runs)
    assert first == second
    for key in ("route_completion", "collisions_per_km", "offroad_per_km", "distance_m", "mean_speed_mps"):
        assert key in first
    assert len(first["records"]) == 1 and first["policy"] == "straight"
    low, high = first["route_completion_ci"]
    assert low <= first["route_completion"] <= high and first["train_seeds"] == []  # trained on nothing
    assert [r["seed"] for r in first["records"]] == first["eval_seeds"]


def test_the_expert_completes_short_routes() -> None:
    result = CliRunner().invoke(
        app, ["eval-drive", "--policy", "expert", *SHORT[:-1], "--episodes", "2", "--json"]
    )
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout.strip().splitlines()[-1])["route_completion"] >= 0.8


def test_eval_drive_wants_exactly_one_policy() -> None:
    result = CliRunner().invoke(app, ["eval-drive", "--episodes", "1"])
    assert result.exit_code == 1
    assert "exactly one of --policy" in result.output


def _tiny_run(root: Path, state: StateForm) -> Path:
    """A tiny trained waypoint run (32 px KARNet, a few steps): the pipeline, not a good driver."""
    import torch

    from tests.karnet_models.test_waypoints import tiny_waypoint_run
    from tests.karnet_models.tiny_dataset import EpisodeSpec, write_tiny_dataset

    torch.set_num_threads(1)
    episodes = (EpisodeSpec("ep-000", (("train", 40),)), EpisodeSpec("ep-001", (("validation", 36),)))
    data = write_tiny_dataset(root / "data", episodes, image_size=32, targets=True)
    return tiny_waypoint_run(data, root, state=state)


@pytest.fixture(scope="module")
def waypoint_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _tiny_run(tmp_path_factory.mktemp("drive"), StateForm.PAPER)


def test_eval_drive_model_drives_a_short_episode_end_to_end_deterministically(waypoint_run: Path) -> None:
    runs = [CliRunner().invoke(app, ["eval-drive", "--model", str(waypoint_run), *SHORT]) for _ in range(2)]
    assert all(r.exit_code == 0 for r in runs), runs[0].output
    first, second = (json.loads(r.stdout.strip().splitlines()[-1]) for r in runs)
    assert first == second
    assert first["policy"] == "model wp" and first["records"][0]["duration_s"] > 0
    # the model's dataset is hand-made (no recorded simulator seeds): nothing to collide with
    assert first["train_seeds"] == [] and len(first["eval_seeds"]) == 1


def test_a_karnet_trained_on_ego_states_drives_too(tmp_path: Path) -> None:
    run = _tiny_run(tmp_path, StateForm.EGO)
    result = CliRunner().invoke(app, ["eval-drive", "--model", str(run), *SHORT])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout.strip().splitlines()[-1])["records"][0]["duration_s"] > 0


def test_eval_drive_mcap_writes_camera_waypoints_ekf_and_actions(waypoint_run: Path, tmp_path: Path) -> None:
    from mcap.reader import make_reader

    args = ["eval-drive", "--model", str(waypoint_run), *SHORT, "--mcap", str(tmp_path / "mcap")]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    with (tmp_path / "mcap" / "episode-0.mcap").open("rb") as f:
        topics = {channel.topic for _, channel, _ in make_reader(f).iter_messages()}
    assert topics == {"/camera/front", "/ekf/corrected", "/plan/waypoints", "/control"}


def test_eval_drive_refuses_mcap_for_the_autopilot(tmp_path: Path) -> None:
    args = ["eval-drive", "--policy", "expert", *SHORT, "--mcap", str(tmp_path)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 1 and "--mcap records a policy's decisions" in result.output


def test_eval_drive_lists_the_training_seeds_of_a_highway_dataset_and_avoids_them(tiny_highway: Path) -> None:
    from karnet_data.sources.highway.rollout import HighwayConfig, recipe_seeds
    from tests.conftest import TINY_HIGHWAY

    args = ["eval-drive", "--policy", "straight", *SHORT, "--data", str(tiny_highway)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["train_seeds"] == recipe_seeds(HighwayConfig(**TINY_HIGHWAY))
    assert not set(report["eval_seeds"]) & set(report["train_seeds"])


def test_the_oracle_and_the_copycat_are_built_in_policies() -> None:
    for name in ("oracle", "copycat"):
        result = CliRunner().invoke(app, ["eval-drive", "--policy", name, *SHORT])
        assert result.exit_code == 0, result.output
        assert json.loads(result.stdout.strip().splitlines()[-1])["policy"] == name
