"""`karnet reproduce` on a micro recipe: every mode and baseline, the report, the pictures, reruns."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_data.sources.highway.rollout import HighwayConfig
from karnet_models.autoencoder import AutoencoderConfig, Latent
from karnet_models.experiment import profiles, recipes
from karnet_models.experiment.profiles import QUICK, STANDARD, ExperimentConfig
from karnet_models.experiment.report import _world_model
from karnet_models.losses import Loss
from karnet_models.training.config import TrainConfig
from karnet_models.windows import StateForm
from karnet_models.world_model import DETAIL_WEIGHTS

MICRO_DATA = HighwayConfig(episodes=3, steps=40)
MICRO = ExperimentConfig(
    seeds=2,
    autoencoder=AutoencoderConfig(widths=(4, 8, 8), latent=Latent.SPATIAL),  # 32 px
    ae=TrainConfig(epochs=None, max_steps=1, batch_size=2, loss=Loss.MSE),
    karnet=TrainConfig(epochs=None, max_steps=1, batch_size=2, loss=Loss.MSE),
    classifier=TrainConfig(epochs=None, max_steps=4, batch_size=4, eval_every=2),
    eval_batch_size=8,
    quality_windows=8,
    bootstrap=50,
    label_ahead_s=(0.0, 0.1),  # two frames: the micro episodes' test blocks are short
    horizons=(1, 2),
    world_model_windows=6,
    compare_absolute=True,
    waypoints=None,  # the micro episodes' test frames are their last 0.3 s: none has 1 s of targets
)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("reproduce") / "quick"
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(profiles.PROFILES, "quick", MICRO)
        patch.setattr(recipes, "highway_recipe", lambda profile: MICRO_DATA)
        args = ["reproduce", "--out", str(out), "--quick", "--device", "cpu", "--workers", "2"]
        result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    return out, result.stdout


def test_results_hold_every_mode_state_and_baseline_for_each_seed(quick_run: tuple[Path, str]) -> None:
    out, _ = quick_run
    results = json.loads((out / "results.json").read_text())
    assert results["default_state"] == "ego" and results["profile"] == "quick"
    assert set(results["fusion_by_state"]) == {"ego", "paper"}
    assert results["fusion"] == results["fusion_by_state"]["ego"]
    assert set(results["fusion"]) == {"none", "late", "early"}
    easy = {"previous_action", "state_rule"}
    assert (
        set(results["baselines"])
        == {"ekf_only_ego", "ekf_only_paper", "latent_only", "majority_class"} | easy
    )
    for name in easy:  # the learning-free answers, each with its spread over seeds
        assert {"balanced_accuracy_mean", "balanced_accuracy_std", "accuracy_mean"} <= set(
            results["baselines"][name]
        )
    assert set(results["label_ahead"]) == {"0", "0.1"} and results["label_ahead_s"] == 0.0
    ahead = results["label_ahead"]["0.1"]
    assert (
        ahead["label_ahead_s"] == 0.1 and ahead["test_windows"] < results["label_ahead"]["0"]["test_windows"]
    )
    assert set(ahead["baselines"]) == set(results["baselines"])
    assert results["label_ahead"]["0"]["fusion_by_state"] == results["fusion_by_state"]
    for mode in results["fusion"].values():
        assert len(mode["balanced_accuracy_per_seed"]) == 2
        assert mode["balanced_accuracy_mean"] == pytest.approx(sum(mode["balanced_accuracy_per_seed"]) / 2)
        assert {"macro_f1_mean", "accuracy_std", "copy_last_msssim_mean"} <= set(mode)
        assert 0.0 < mode["msssim_mean"] <= 1.0
    assert 0.0 < results["autoencoder"]["msssim_mean"] <= 1.0
    assert 0.0 < results["autoencoder"]["mean_frame_msssim"] <= 1.0
    assert 0.0 < results["copy_last_msssim"] <= 1.0
    # none reads no state: one run serves both forms
    assert results["fusion_by_state"]["paper"]["none"] == results["fusion"]["none"]
    assert results["dataset"]["version_id"] in (out / "report.md").read_text()


def test_the_world_model_is_scored_at_each_horizon_beside_its_baselines(quick_run: tuple[Path, str]) -> None:
    out, _ = quick_run
    world = json.loads((out / "results.json").read_text())["world_model"]
    assert world["horizons"] == [1, 2] and world["compared_horizon"] == 2
    for mode in ("none", "late-ego", "early-ego", "late-paper", "early-paper", "none-absolute"):
        for h in (1, 2):
            cell = world[mode][f"horizon_{h}"]
            assert 0.0 < cell["msssim_mean"] <= 1.0 and len(cell["msssim_per_seed"]) == 2
    assert set(world["baselines"]) >= {
        "copy_last",
        "latent_copy",
        "ae_ceiling",
        "ego_warp",
    }  # a heading-up recipe
    for state in ("ego", "paper"):
        pairs = world["comparison"][state]
        assert {"late-" + state + " vs none", "early-" + state + " vs copy_last", "none vs ego_warp"} <= set(
            pairs
        )
        assert all(d["low"] <= d["high"] for d in pairs.values())
    assert "none vs none-absolute" in world["comparison"]["ego"]
    report = (out / "report.md").read_text()
    assert "## The world model at horizons" in report and "karnet-none-world-model.png" in report


def test_the_world_model_is_also_read_out_with_the_last_frame_s_detail(quick_run: tuple[Path, str]) -> None:
    """Weights fitted on each seed's validation split, one a horizon; the readout's differences against
    copy-last and the ceiling; the report's section rendered again from results.json is the same text
    (its rows in the run's order, though the file's keys are sorted)."""
    out, _ = quick_run
    results = json.loads((out / "results.json").read_text())
    detail = results["world_model"]["detail"]
    assert detail["fit_split"] == "validation"
    for mode in ("none", "late-ego", "early-paper", "none-absolute"):
        assert len(detail[mode]["weights_per_seed"]) == 2
        assert all(len(w) == 2 and set(w) <= set(DETAIL_WEIGHTS) for w in detail[mode]["weights_per_seed"])
        assert 0.0 < detail[mode]["horizon_1"]["msssim_mean"] <= 1.0
    assert set(detail["comparison"]) == {"horizon_1", "horizon_2"}
    assert {"early-ego vs copy_last", "none vs ae_ceiling"} <= set(detail["comparison"]["horizon_1"])
    seed = results["per_seed"][0]["world_model"]["late-ego"]
    assert seed["detail"]["weights"] == detail["late-ego"]["weights_per_seed"][0]
    report = (out / "report.md").read_text()
    assert "KARNet late-ego + last frame's detail" in report
    assert "\n".join(_world_model(results, out, out / "figures")) in report


def test_the_report_states_a_verdict_with_intervals_for_each_state_form(quick_run: tuple[Path, str]) -> None:
    out, stdout = quick_run
    results = json.loads((out / "results.json").read_text())
    report = (out / "report.md").read_text()
    for state in ("ego", "paper"):
        comparison = results["comparison"][state]
        for pair in (
            "late-none",
            "early-late",
            "early-none",
            "late-ekf_only",
            "early-previous_action",
            "none-state_rule",
        ):
            d = comparison["differences"][pair]
            assert d["low"] <= d["high"] and d["seeds"] == 2
        assert comparison["sentence"] in report and comparison["sentence"] in " ".join(stdout.split())
        assert f"State `{state}`: early > late > none" in comparison["sentence"]


def test_every_picture_the_report_links_exists(quick_run: tuple[Path, str]) -> None:
    out, _ = quick_run
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", (out / "report.md").read_text())
    assert len(links) >= 8
    assert all((out / link).is_file() for link in links)
    for stage in ("ae", "karnet", "classifiers"):  # learning curves of every stage
        assert f"figures/curves-{stage}.png" in links


def test_a_rerun_on_one_worker_reuses_the_dataset_and_gives_the_same_numbers(
    quick_run: tuple[Path, str],
) -> None:
    """The first run trained its stages side by side on two processes (`jobs`), this one in order here."""
    out, _ = quick_run
    first = json.loads((out / "results.json").read_text())
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(profiles.PROFILES, "quick", MICRO)
        patch.setattr(recipes, "highway_recipe", lambda profile: MICRO_DATA)
        args = ["reproduce", "--out", str(out), "--quick", "--device", "cpu", "--workers", "1"]
        result = CliRunner().invoke(app, args)
    assert result.exit_code == 0 and "reusing the dataset" in result.output
    second = json.loads((out / "results.json").read_text())
    keys = (
        "fusion_by_state",
        "baselines",
        "autoencoder",
        "comparison",
        "label_ahead",
        "world_model",
        "per_seed",
    )
    for key in keys:
        assert second[key] == first[key], key


def test_the_profiles_fit_their_budgets_and_keep_the_paper_head() -> None:
    assert QUICK.seeds == 1 and STANDARD.seeds >= 3 and ExperimentConfig().seeds == 5
    for profile in (QUICK, STANDARD, ExperimentConfig()):
        assert profile.states[0] == "ego"  # the form `fusion.<mode>` reports
        assert profile.classifier.max_steps == 3000 and profile.classifier.eval_every == 100
        assert profile.classifier.batch_size == 64 and profile.classifier.lr == 1e-3
    assert QUICK.autoencoder.image_size == STANDARD.autoencoder.image_size == 64
    assert STANDARD.label_ahead_s == (0.0, 0.5) and QUICK.label_ahead_s == (0.0,)
    assert ExperimentConfig().autoencoder == AutoencoderConfig()  # the paper's, for a GPU


def test_quick_and_standard_together_are_refused(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["reproduce", "--out", str(tmp_path), "--quick", "--standard"])
    assert result.exit_code != 0 and "not both" in result.output


def test_a_dataset_without_test_windows_for_the_waypoint_heads_is_refused_before_training(
    quick_run: tuple[Path, str], tmp_path: Path
) -> None:
    import dataclasses

    from karnet_models.errors import WindowError
    from karnet_models.experiment.reproduce import run_experiment
    from karnet_models.training.stages import Runtime

    out, _ = quick_run  # the micro episodes' test frames are their last 0.3 s: none has 1 s of targets
    config = dataclasses.replace(MICRO, waypoints=TrainConfig(epochs=None, max_steps=2, batch_size=4))
    with pytest.raises(WindowError, match=r"\(test\): no window with driving targets .*\(waypoints=None\)"):
        run_experiment(config, out / "dataset", tmp_path / "o", runtime=Runtime(device="cpu"))
    assert not (tmp_path / "o" / "runs").exists()  # nothing trained


def test_a_karnet_without_detail_weights_leaves_the_readout_out_instead_of_failing() -> None:
    """A validation split with no window long enough gives no detail weights (reproduce catches the
    WindowError): the world model's results then have no "detail", the rest is scored."""
    from types import SimpleNamespace

    from karnet_models.experiment.reproduce import world_model_results
    from karnet_models.world_model import WindowScores

    rng = np.random.default_rng(0)

    def scores() -> WindowScores:
        base = {b: rng.uniform(0.5, 1.0, (5, 2)) for b in ("copy_last", "latent_copy", "ae_ceiling")}
        return WindowScores(
            (1, 2), 0.05, rng.uniform(0.5, 1.0, (5, 2)), base, rng.uniform(0.5, 1.0, (5, 2, 5))
        )

    names = ("none", "late-ego", "early-ego")
    fitted = [SimpleNamespace(seed=k, world={n: scores() for n in names}, detail=dict.fromkeys(names, (1.0, 0.0)))
              for k in range(2)]  # fmt: skip
    config = dataclasses.replace(MICRO, states=(StateForm.EGO,), compare_absolute=False)
    found = world_model_results(fitted, config)  # type: ignore[arg-type]
    assert found["detail"]["late-ego"]["weights_per_seed"] == [[1.0, 0.0], [1.0, 0.0]]
    assert found["detail"]["none"]["horizon_1"]["msssim_mean"] == pytest.approx(
        np.mean([s.world["none"].detail[:, 0, 4].mean() for s in fitted])  # w = 1 is the grid's last
    )
    fitted[1].detail["early-ego"] = None
    found = world_model_results(fitted, config)  # type: ignore[arg-type]
    assert "detail" not in found and found["early-ego"]["horizon_2"]["msssim_mean"] > 0.0
