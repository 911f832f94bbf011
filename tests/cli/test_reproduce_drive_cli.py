"""`karnet reproduce --drive` on a micro recipe: every cell trained and driven, the table, reruns."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_data.sources.highway.rollout import HighwayConfig
from karnet_models.autoencoder import AutoencoderConfig, Latent
from karnet_models.experiment import profiles, recipes
from karnet_models.experiment.closed_loop.environment import DriveConfig
from karnet_models.experiment.drive_report import drive_table
from karnet_models.experiment.profiles import (
    DRIVE_QUICK,
    DRIVE_STANDARD,
    QUICK,
    STANDARD,
    DaggerConfig,
    DriveExperimentConfig,
    ExperimentConfig,
    RlConfig,
)
from karnet_models.losses import Loss
from karnet_models.training.config import TrainConfig

MICRO_DATA = HighwayConfig(episodes=3, steps=60)
ONE = TrainConfig(epochs=None, max_steps=1, batch_size=2, loss=Loss.MSE)
MICRO = DriveExperimentConfig(
    seeds=2,
    autoencoder=AutoencoderConfig(widths=(4, 8, 8), latent=Latent.SPATIAL),  # 32 px
    ae=ONE,
    karnet=ONE,
    waypoints=TrainConfig(epochs=None, max_steps=2, batch_size=4),
    episodes=1,
    dagger=DaggerConfig(rounds=1, episodes=1),
    dagger_cells=("none",),
)
SHORT = DriveConfig(route_m=15.0, time_limit_s=2.0)


MICRO_RL = RlConfig(steps=40, imitation_steps=20, imitation_epochs=5, critic_warmup=20, batch_size=8)


def _reproduce(out: Path, config: DriveExperimentConfig = MICRO, flag: str = "--drive") -> tuple[int, str]:
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(profiles.DRIVE_PROFILES, "quick", config)
        patch.setitem(profiles.RL_PROFILES, "quick", MICRO_RL)
        patch.setattr(recipes, "highway_recipe", lambda profile: MICRO_DATA)  # drive_recipe perturbs it
        patch.setattr(recipes, "closed_loop_recipe", lambda: SHORT)
        args = ["reproduce", flag, "--out", str(out), "--quick", "--device", "cpu"]
        result = CliRunner().invoke(app, args)
    return result.exit_code, result.output


@pytest.fixture(scope="module")
def drive_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("reproduce-drive") / "quick"
    code, output = _reproduce(out)
    assert code == 0, output
    return out, output


def test_every_cell_is_trained_and_driven_for_each_seed(drive_run: tuple[Path, str]) -> None:
    out, _ = drive_run
    results = json.loads((out / "results.json").read_text())
    assert results["experiment"] == "drive" and results["profile"] == "quick" and results["episodes"] == 1
    assert set(results["drive_by_state"]) == {"ego", "paper"}
    assert set(results["baselines"]) == {"expert", "oracle", "copycat", "straight"}
    assert (
        results["eval_seeds"]
        and results["train_seeds"]
        and not set(results["eval_seeds"]) & set(results["train_seeds"])
    )  # no evaluation episode is a training episode
    for values in results["baselines"].values():
        low, high = values["route_completion_ci"]
        assert low <= values["route_completion"] <= high and "infractions_per_km" in values
    for state in ("ego", "paper"):
        for mode in ("none", "late", "early"):
            cell = results["drive_by_state"][state][mode]
            per_seed = cell["route_completion_per_seed"]
            assert len(per_seed) == 2 and all(0.0 <= v <= 1.0 for v in per_seed)
            assert cell["route_completion_mean"] == pytest.approx(sum(per_seed) / 2)
            assert {"offroad_per_km_mean", "distance_m_std", "waypoint_val_loss_mean"} <= set(cell)
            assert {"route_completion_ci", "infractions_per_km_mean", "infractions_per_km_ci"} <= set(cell)
    for state in ("ego", "paper"):  # the part every fused cell holds, trained and driven the same way
        alone = results["state_only_by_state"][state]
        assert len(alone["route_completion_per_seed"]) == 2 and "waypoint_val_loss_mean" in alone
    # none reads no state: one run serves both forms
    assert results["drive_by_state"]["paper"]["none"] == results["drive_by_state"]["ego"]["none"]
    # DAgger ran for the images-only model alone: its last round, and route completion after each round
    dagger = results["dagger_by_state"]
    assert {s: set(m) for s, m in dagger.items()} == {"ego": {"none"}, "paper": {"none"}}
    after = dagger["ego"]["none"]
    assert len(after["route_completion_per_seed"]) == 2 and "route_completion_ci" in after
    assert {
        "infractions_per_km_mean",
        "route_completion_round_0_mean",
        "route_completion_round_1_mean",
    } <= set(after)
    assert (
        after["route_completion_round_0_per_seed"]
        == results["drive_by_state"]["ego"]["none"]["route_completion_per_seed"]
    )
    assert after["frames_round_1_mean"] > after["frames_round_0_mean"]  # the drives were added
    paired = after["minus_cloning"]
    assert paired["low"] <= paired["difference"] <= paired["high"]
    assert (out / "runs" / "seed-1" / "dagger-none" / "dataset-r01" / "meta" / "manifest.json").is_file()
    for name in ("ae", "karnet-none", "karnet-late-ego", "waypoints-early-paper"):
        assert (out / "runs" / "seed-1" / name / "best.pt").is_file(), name
    assert results["baselines"]["expert"]["route_completion"] >= 0.8  # 15 m in 2 s: it nearly makes it
    assert results["wall_time_s"] > 0 and results["drive"]["route_m"] == 15.0
    assert results["data"]["steering_impulse_rad"] == recipes.DRIVE_STEERING_IMPULSE_RAD > 0


def test_the_report_holds_the_table_with_the_baselines_and_every_mode(drive_run: tuple[Path, str]) -> None:
    out, output = drive_run
    report = (out / "report.md").read_text()
    table = json.loads((out / "results.json").read_text())["drive_table"]
    assert table in report and "| policy | route completion |" in output
    rows = [line for line in table.splitlines()[2:]]
    # expert, oracle, copycat, straight, none (+ DAgger), late / early / the EKF state alone x ego / paper
    assert len(rows) == 12
    assert [r.split(":")[0] for r in rows[:4]] == ["| expert", "| oracle", "| copycat", "| straight"]
    assert rows[4].startswith("| KARNet, no EKF state |")
    assert rows[5].startswith("| KARNet, no EKF state, after 1 DAgger rounds |")
    assert rows[6].startswith("| KARNet, late fusion (ego)")
    assert rows[8].startswith("| EKF state alone (ego), no frames |")
    assert rows[11].startswith("| EKF state alone (paper), no frames |")
    reread = json.loads((out / "results.json").read_text())  # sorted keys: the rows keep their order
    assert drive_table(reread) == table.splitlines()
    assert " ± " not in "".join(drive_table(reread | {"seeds": 1}))  # one seed has no spread
    assert "KARNet, early fusion (paper)" in table and " ± " in rows[4]
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert len(links) == 9 and all((out / link).is_file() for link in links)  # waypoints.png per cell
    assert "figures/dagger.png" in links and "## DAgger: route completion after each round" in report
    assert "figures/paths.png" in links  # every policy's episodes on the track
    assert "- none (ego): DAgger − behaviour cloning = " in report


def test_dagger_rounds_restore_the_base_episodes_from_the_cache(drive_run: tuple[Path, str]) -> None:
    """The dataset's episodes, kept at its build, are restored into every round's aggregate: its base
    shards are the dataset's, byte for byte (and the drive logs' episodes join the cache)."""
    out, _ = drive_run
    base = out / "dataset" / "data"
    shards = sorted(p.relative_to(base) for p in base.rglob("*.parquet"))
    for seed in (0, 1):
        aggregate = out / "runs" / f"seed-{seed}" / "dagger-none" / "dataset-r01" / "data"
        assert all((aggregate / s).read_bytes() == (base / s).read_bytes() for s in shards)
    assert len(list((out / "episode-cache").iterdir())) == MICRO_DATA.episodes + 2  # + one log per seed


def test_a_rerun_reuses_the_dataset_and_drives_the_same_numbers(drive_run: tuple[Path, str]) -> None:
    out, _ = drive_run
    first = json.loads((out / "results.json").read_text())
    # seed 0 alone (half the time of a full rerun): the seed's runs are retrained and driven again
    code, output = _reproduce(out, dataclasses.replace(MICRO, seeds=1))
    assert code == 0 and "reusing the dataset" in output
    second = json.loads((out / "results.json").read_text())
    assert second["per_seed"] == first["per_seed"][:1]
    assert second["baselines"] == first["baselines"]


def test_the_drive_profiles_keep_the_seed_counts_the_help_shows() -> None:
    assert (DRIVE_QUICK.seeds, DRIVE_STANDARD.seeds, DriveExperimentConfig().seeds) == (
        QUICK.seeds,
        STANDARD.seeds,
        ExperimentConfig().seeds,
    )  # `--seeds` shows one default text for both experiments
    assert DRIVE_QUICK.autoencoder == QUICK.autoencoder and DRIVE_QUICK.states[0] == "ego"


def test_reproduce_rl_trains_each_cell_by_rl_and_scores_it_before_and_after(tmp_path: Path) -> None:
    config = dataclasses.replace(MICRO, seeds=1, rl_cells=("late-ego", "early-ego"))
    code, output = _reproduce(tmp_path / "rl", config, flag="--rl")
    assert code == 0, output
    results = json.loads((tmp_path / "rl" / "results.json").read_text())
    assert results["dagger_by_state"] == {}  # --rl drives RL, not DAgger
    for mode in ("late", "early"):
        cell = results["rl_by_state"]["ego"][mode]
        low, high = cell["reward_ci"]
        assert low <= cell["reward_mean"] <= high and "route_completion_ci" in cell
        assert 0.0 <= cell["route_completion_before_mean"] <= 1.0
        gain = cell["minus_before"]  # paired on the same episodes: the mean of the differences
        assert gain["low"] <= gain["difference"] <= gain["high"]
        assert gain["difference"] == pytest.approx(
            cell["route_completion_mean"] - cell["route_completion_before_mean"]
        )
        assert (tmp_path / "rl" / "runs" / "seed-0" / f"rl-{mode}-ego" / "model.zip").is_file()
    report = (tmp_path / "rl" / "report.md").read_text()
    assert "## Reinforcement learning on the frozen KARNet" in report
    assert "- late fusion (ego): after − before = " in report and " in route completion, after" in report
    assert "- ego: early − late = " in report and "(the paper: 6324 early against 715.2 late)" in report
    assert (tmp_path / "rl" / "figures" / "rl.png").is_file()
