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


def test_a_residual_agent_that_never_moved_drives_as_its_imitation_start(
    waypoints: Path, tmp_path: Path
) -> None:
    """--residual: the agent's action corrects the waypoint network's, from a zero correction; with the
    actor held still (the critic's warm-up outlasts the run) it is the imitation policy exactly. The
    critic learns from scaled 3-step returns meanwhile."""
    out = tmp_path / "residual"
    swap = {"50": "1000", "100": "30"}  # --critic-warmup 1000 > --steps; a checkpoint every 30 steps
    short = [swap.get(a, a) for a in SHORT]
    args = ["train", "rl", "--init", str(waypoints), "--out", str(out), "--steps", "60", "--residual", "0.2",
            "--noise-sigma", "0.5", "--reward-scale", "0.01", "--n-steps", "3", *short, "--json"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    brief = json.loads(result.stdout.strip().splitlines()[-1])
    assert brief["config"]["residual"] == 0.2 and brief["config"]["noise_sigma"] == 0.5
    assert brief["config"]["reward_scale"] == 0.01 and brief["config"]["n_steps"] == 3
    assert (out / "replay.pkl").is_file()  # the scaled n-step buffer pickles (a resume reads it)
    before, after = brief["before"], brief["after"]
    assert after["route_completion_mean"] == pytest.approx(before["route_completion_mean"], abs=1e-6)
    assert after["reward_mean"] == pytest.approx(before["reward_mean"], rel=1e-4)
    changed = [a if a != "0.2" else "0.3" for a in args[:-1]]
    refused = CliRunner().invoke(app, [*changed, "--resume"])
    assert (
        refused.exit_code == 1 and "was trained with --residual 0.2; resume with the same" in refused.output
    )
    noisier = [a if a != "0.5" else "0.3" for a in args[:-1]]  # SB3's load would keep the checkpoint's
    refused = CliRunner().invoke(app, [*noisier, "--resume"])
    assert refused.exit_code == 1 and "was trained with --noise-sigma 0.5; resume" in refused.output


def test_train_rl_refuses_a_residual_target_without_a_residual(waypoints: Path, tmp_path: Path) -> None:
    args = ["train", "rl", "--init", str(waypoints), "--out", str(tmp_path / "o"), "--residual-on", "speed"]
    result = CliRunner().invoke(app, [*args, *SHORT])
    assert result.exit_code == 1 and "--residual-on needs a --residual above 0" in result.output


def test_train_rl_refuses_a_karnet_the_waypoints_were_not_trained_on(waypoints: Path, tmp_path: Path) -> None:
    args = ["train", "rl", "--init", str(waypoints), "--karnet", str(tmp_path), "--out", str(tmp_path / "o")]
    result = CliRunner().invoke(app, [*args, *SHORT])
    assert result.exit_code == 1 and "was trained on the KARNet" in result.output


def test_train_rl_learns_in_two_environments_side_by_side_and_resumes_them(
    waypoints: Path, tmp_path: Path
) -> None:
    """--envs 2: two DriveEnvs in SubprocVecEnv; each step of the learner is a step of both, the episodes
    of both reach monitor.csv, and the checkpoint keeps both environments' draws for --resume."""
    out = tmp_path / "rl2"
    short = [a if a != "100" else "20" for a in SHORT]  # checkpoint every 20 steps
    args = [
        "train",
        "rl",
        "--init",
        str(waypoints),
        "--out",
        str(out),
        "--steps",
        "60",
        "--envs",
        "2",
        *short,
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    full = json.loads((out / "rl.json").read_text())
    assert full["config"]["envs"] == 2 and len(full["after"]["episodes"]) == 1
    draws = json.loads((out / "env_rng.json").read_text())
    assert isinstance(draws, list) and len(draws) == 2 and draws[0] != draws[1]
    with (out / "monitor.csv").open() as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    assert len(rows) >= 2 and {"r", "l", "sum_out"} <= set(rows[0])  # 2 s episodes: several in 60 steps
    before = (out / "monitor.csv").read_text()
    again = CliRunner().invoke(app, [*args[:6], "--steps", "140", "--envs", "2", *short, "--resume"])
    assert again.exit_code == 0, again.output
    after = (out / "monitor.csv").read_text()
    assert after.startswith(before) and len(after) > len(before)  # appended to, not rewritten
    assert sum(line.startswith("#") for line in after.splitlines()) == 1
    wrong = CliRunner().invoke(app, [*args[:6], "--steps", "160", "--envs", "1", *short, "--resume"])
    assert wrong.exit_code != 0 and "resume with --envs 2" in wrong.output
