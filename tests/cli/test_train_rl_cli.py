"""`karnet train rl` end to end on CPU: imitation, 200 TD3 steps, the evaluation before and after, resume."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_models.windows import StateForm

SHORT = ["--imitation-steps", "40", "--critic-warmup", "50", "--checkpoint-every", "100", "--batch-size", "16",
         "--eval-episodes", "1", "--route-m", "20", "--time-limit-s", "2", "--device", "cpu"]  # fmt: skip


@pytest.fixture(scope="module")
def waypoints(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.cli.test_eval_drive_cli import _tiny_run

    return _tiny_run(tmp_path_factory.mktemp("rl"), StateForm.EGO)


def test_train_rl_learns_200_steps_and_scores_the_agent_beside_its_imitation_start(
    waypoints: Path, tmp_path: Path
) -> None:
    out = tmp_path / "rl"
    args = ["train", "rl", "--init", str(waypoints), "--out", str(out), "--steps", "200", *SHORT, "--json"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    brief = json.loads(result.stdout.strip().splitlines()[-1])
    for name in ("before", "after"):
        r = brief[name]
        low, high = r["reward_ci"]
        assert low <= r["reward_mean"] <= high and 0.0 <= r["route_completion_mean"] <= 1.0
        assert {"collision_mean", "v_lon_mean", "out_mean", "lateral_mean"} <= set(r)
    assert brief["route_completion_before_mean"] == brief["before"]["route_completion_mean"]
    for name in ("model.zip", "last.zip", "replay.pkl", "env_rng.json", "monitor.csv", "rl.json"):
        assert (out / name).is_file(), name
    with (out / "monitor.csv").open() as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    assert rows and {"r", "l", "sum_collision", "sum_v_lon"} <= set(rows[0])  # each episode's terms
    full = json.loads((out / "rl.json").read_text())
    assert full["versions"]["stable_baselines3"] and len(full["after"]["episodes"]) == 1

    again = CliRunner().invoke(app, [*args[:-1], "--steps", "100", "--resume"])
    assert again.exit_code == 0, again.output  # continues from last.zip and its replay buffer


def test_train_rl_refuses_a_karnet_the_waypoints_were_not_trained_on(waypoints: Path, tmp_path: Path) -> None:
    args = ["train", "rl", "--init", str(waypoints), "--karnet", str(tmp_path), "--out", str(tmp_path / "o")]
    result = CliRunner().invoke(app, [*args, *SHORT])
    assert result.exit_code == 1 and "was trained on the KARNet" in result.output
