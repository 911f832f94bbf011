"""`karnet reproduce` on a micro recipe: every mode and baseline, the report, the pictures, reruns."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from karnet_cli import reproduce as command
from karnet_cli.app import app
from karnet_data.sources.highway.rollout import HighwayConfig
from karnet_models.experiment import reproduce
from karnet_models.experiment.reproduce import ExperimentConfig, conclusion
from karnet_models.training.config import TrainConfig

MICRO_DATA = HighwayConfig(episodes=3, steps=40)
MICRO = ExperimentConfig(
    seeds=2,
    ae=TrainConfig(epochs=None, max_steps=1, batch_size=2),
    karnet=TrainConfig(epochs=None, max_steps=1, batch_size=2),
    classifier=TrainConfig(epochs=None, max_steps=2, batch_size=4),
    eval_batch_size=8,
)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("reproduce") / "quick"
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(reproduce, "QUICK", MICRO)
        patch.setattr(command, "highway_recipe", lambda quick: MICRO_DATA)
        result = CliRunner().invoke(app, ["reproduce", "--out", str(out), "--quick", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    return out, result.stdout


def test_results_hold_every_mode_and_baseline_for_each_seed(quick_run: tuple[Path, str]) -> None:
    out, _ = quick_run
    results = json.loads((out / "results.json").read_text())
    assert set(results["fusion"]) == {"none", "late", "early"}
    assert set(results["baselines"]) == {"ekf_only", "latent_only"}
    for mode in results["fusion"].values():
        assert len(mode["accuracy_per_seed"]) == 2
        assert mode["accuracy_mean"] == pytest.approx(sum(mode["accuracy_per_seed"]) / 2)
        assert 0.0 < mode["msssim_mean"] <= 1.0
    assert results["dataset"]["version_id"] in (out / "report.md").read_text()


def test_every_picture_the_report_links_exists(quick_run: tuple[Path, str]) -> None:
    out, _ = quick_run
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", (out / "report.md").read_text())
    assert len(links) >= 8
    assert all((out / link).is_file() for link in links)


def test_a_rerun_reuses_the_dataset_and_gives_the_same_numbers(quick_run: tuple[Path, str]) -> None:
    out, _ = quick_run
    first = json.loads((out / "results.json").read_text())
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(reproduce, "QUICK", MICRO)
        patch.setattr(command, "highway_recipe", lambda quick: MICRO_DATA)
        result = CliRunner().invoke(app, ["reproduce", "--out", str(out), "--quick", "--device", "cpu"])
    assert result.exit_code == 0 and "reusing the dataset" in result.output
    second = json.loads((out / "results.json").read_text())
    assert second["fusion"] == first["fusion"] and second["baselines"] == first["baselines"]


def test_conclusion_states_the_order_and_the_spread() -> None:
    def mode(mean: float, std: float) -> dict[str, float]:
        return {"accuracy_mean": mean, "accuracy_std": std}

    held = conclusion({"none": mode(0.4, 0.01), "late": mode(0.5, 0.01), "early": mode(0.6, 0.01)})
    assert held["order_early_late_none_held"] and "held" in held["sentence"]
    assert held["gaps"]["early-late"]["exceeds_spread"]
    noisy = conclusion({"none": mode(0.5, 0.2), "late": mode(0.45, 0.2), "early": mode(0.52, 0.2)})
    assert not noisy["order_early_late_none_held"]
    assert "No gap between modes exceeds the spread" in noisy["sentence"]
