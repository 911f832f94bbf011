"""`karnet reproduce --data`: the sim-to-real table end to end, on Udacity-shaped bags whose frames the
forward camera drew (so that sim and "real" share a geometry), at 10 Hz against 20 Hz sim data."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_data.build.pipeline import build_dataset
from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource, highway_ingest_config
from karnet_models.autoencoder import AutoencoderConfig, Latent
from karnet_models.experiment import profiles, recipes
from karnet_models.experiment.profiles import TRANSFER_QUICK, TransferConfig
from karnet_models.experiment.transfer import INITS, INPUTS
from karnet_models.losses import Loss
from karnet_models.training.config import TrainConfig
from karnet_models.training.run_folder import read_run_config
from karnet_models.windows import span_frames
from tests.karnet_data.sim_bag import udacity_like, write_sim_drives

ONE = TrainConfig(epochs=None, max_steps=1, batch_size=2, loss=Loss.MSE)
MICRO = TransferConfig(
    seeds=2,
    autoencoder=AutoencoderConfig(widths=(4, 8, 8), latent=Latent.SPATIAL),  # 32 px
    pretrain_ae=ONE,
    pretrain_karnet=dataclasses.replace(ONE, freeze_autoencoder=True, latent_loss=True),
    ae=ONE,
    karnet=dataclasses.replace(ONE, freeze_autoencoder=True, latent_loss=True),
    classifier=TrainConfig(epochs=None, max_steps=2, batch_size=8, eval_every=1),
    bootstrap=50,
)
SIM = HighwayConfig(view="front", image_px=32, camera_hz=20, episodes=3, steps=60, seed=3)
runner = CliRunner()


def _reproduce(args: list[str]) -> tuple[int, str]:
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(profiles.TRANSFER_PROFILES, "quick", MICRO)
        patch.setattr(recipes, "highway_recipe", lambda profile: SIM)
        result = runner.invoke(app, ["reproduce", *args, "--quick", "--device", "cpu"])
    return result.exit_code, result.output


@pytest.fixture(scope="module")
def real(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two 10 Hz drives in the Udacity layout, ingested as a user would."""
    root = tmp_path_factory.mktemp("transfer")
    write_sim_drives(root / "bags", udacity_like(image_px=32, camera_hz=10, steps=60))
    result = runner.invoke(app, ["ingest", "udacity", str(root / "bags"), "--out", str(root / "real")])
    assert result.exit_code == 0, result.output
    return root / "real"


@pytest.fixture(scope="module")
def table(real: Path) -> tuple[Path, str]:
    sim = real.parent / "sim"
    build_dataset(HighwaySource(SIM), highway_ingest_config(), sim)
    out = real.parent / "out"
    code, output = _reproduce(["--data", str(real), "--pretrain-data", str(sim), "--out", str(out)])
    assert code == 0, output
    return out, output


def test_the_udacity_shaped_drives_ingest_as_two_episodes_at_their_own_rate(real: Path) -> None:
    info = json.loads((real / "meta" / "info.json").read_text())
    assert info["episodes"] == 2 and info["fps"] == pytest.approx(10.0, rel=0.02)


def test_results_hold_every_cell_with_mean_and_std_and_the_easy_answers(table: tuple[Path, str]) -> None:
    out, output = table
    results = json.loads((out / "results.json").read_text())
    for init in INITS:
        for input_ in INPUTS:
            cell = results["transfer"][init][input_]
            for key in ("accuracy_mean", "accuracy_std", "balanced_accuracy_mean", "balanced_accuracy_std"):
                assert 0.0 <= cell[key] <= 1.0, (init, input_, key)
            assert len(cell["balanced_accuracy_per_seed"]) == 2
    assert set(results["baselines"]) == {
        "majority_class",
        "previous_action",
        "state_rule",
        "ekf_only",
        "latent_only",
    }
    assert "pretrained/images-scratch/images" in results["comparison"]
    assert "report:" in output and (out / "figures" / "transfer.png").is_file()
    report = (out / "report.md").read_text()
    assert "45.92 ± 1.66" in report and "77.24 ± 1.24" in report  # the paper's row beside ours


def test_windows_are_seconds_made_frames_at_each_datasets_rate(table: tuple[Path, str]) -> None:
    results = json.loads((table[0] / "results.json").read_text())
    windows = results["windows"]
    assert (windows["data"]["karnet_window"], windows["data"]["karnet_horizon"]) == (6, 5)  # 0.6 s at 10 Hz
    assert (windows["pretrain_data"]["karnet_window"], windows["pretrain_data"]["karnet_horizon"]) == (12, 10)
    run = read_run_config(table[0] / "runs" / "seed-0" / "karnet-scratch-images")
    assert (run.train.window, run.train.horizon) == (6, 5)


def test_the_pretrained_cells_start_from_the_sim_runs_and_the_scratch_cells_from_nothing(
    table: tuple[Path, str],
) -> None:
    runs = table[0] / "runs"
    sim_version = json.loads((runs.parent / "results.json").read_text())["pretrain_dataset"]["version_id"]
    ae = read_run_config(runs / "seed-1" / "ae-pretrained")
    assert ae.init is not None and Path(ae.init.run) == runs / "pretrain" / "ae"
    assert ae.init.version_id == sim_version
    for input_ in INPUTS:
        tuned = read_run_config(runs / "seed-1" / f"karnet-pretrained-{input_}")
        assert tuned.init is not None and Path(tuned.init.run) == runs / "pretrain" / f"karnet-{input_}"
        assert tuned.parents["ae"] == str(runs / "seed-1" / "ae-pretrained")  # the fine-tuned autoencoder
        assert read_run_config(runs / "seed-1" / f"karnet-scratch-{input_}").init is None


def test_without_pretrain_data_the_front_view_recipe_is_built_at_the_real_rate_and_a_rerun_repeats_it(
    real: Path, tmp_path: Path
) -> None:
    tables = []
    for _ in range(2):  # the second run reuses OUT/pretrain-data and retrains every run afresh
        with pytest.MonkeyPatch.context() as patch:
            patch.setitem(profiles.TRANSFER_PROFILES, "quick", dataclasses.replace(MICRO, seeds=1))
            patch.setattr(recipes, "highway_recipe", lambda profile: SIM)
            result = runner.invoke(app, ["reproduce", "--data", str(real), "--out", str(tmp_path), "--quick"])
        assert result.exit_code == 0, result.output
        tables.append(json.loads((tmp_path / "results.json").read_text()))
    results = tables[0]
    assert results["pretrain_recipe"]["view"] == "front" and results["pretrain_recipe"]["camera_hz"] == 10
    assert results["windows"]["pretrain_data"]["karnet_window"] == 6
    assert "reusing the dataset" in result.output
    assert [t["transfer"] for t in tables] == [results["transfer"]] * 2  # same arguments, same numbers
    assert tables[1]["comparison"] == results["comparison"]


def test_pretraining_on_the_data_itself_or_writing_into_it_is_refused(real: Path, tmp_path: Path) -> None:
    code, output = _reproduce(["--data", str(real), "--pretrain-data", str(real), "--out", str(tmp_path)])
    assert code != 0 and "pretraining would see the test frames" in output
    code, output = _reproduce(["--data", str(real), "--out", str(real / "out")])
    assert code == 2 and "lies inside the dataset" in output and not (real / "out").exists()


def test_the_sim_rate_follows_the_real_one_where_the_simulator_can_render_it() -> None:
    rates = {
        fps: recipes.transfer_recipe("quick", fps).camera_hz for fps in (10.0, 20.0, 25.0, 29.97, 30.0, 15.0)
    }
    assert rates == {10.0: 10, 20.0: 20, 25.0: 25, 29.97: 20, 30.0: 20, 15.0: 20}
    assert (span_frames(0.6, 30.0), span_frames(0.5, 10.0), span_frames(0.05, 10.0)) == (18, 5, 1)


def test_misused_flags_are_refused_in_one_line(tmp_path: Path) -> None:
    code, output = _reproduce(["--pretrain-data", str(tmp_path), "--out", str(tmp_path)])
    assert code == 2 and "give --data too" in output
    code, output = _reproduce(["--data", str(tmp_path), "--drive", "--out", str(tmp_path)])
    assert code == 2 and "separate tables" in output
    code, output = _reproduce(["--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")])
    assert code != 0 and "nowhere" in output


def test_the_quick_profile_keeps_two_seeds_and_the_papers_classifier_head() -> None:
    assert TRANSFER_QUICK.seeds == 2 and TRANSFER_QUICK.autoencoder.image_size == 64
    assert TRANSFER_QUICK.classifier.batch_size == 64 and TRANSFER_QUICK.classifier.lr == 1e-3
