"""`--init RUN` on every stage: a fresh run starts from RUN's best.pt, configs must agree, a resume keeps
its own last.pt, and the run records where it started."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_models.autoencoder import AutoencoderConfig, Latent
from karnet_models.errors import RunError
from karnet_models.karnet import Fusion
from karnet_models.losses import Loss
from karnet_models.training import loop, registry
from karnet_models.training.config import Stage
from karnet_models.training.finetune import OWN_STATE
from karnet_models.training.run_folder import load_checkpoint, read_run_config
from karnet_models.training.stages import Runtime
from karnet_models.windows import StateForm
from tests.karnet_models.tiny_dataset import write_tiny_dataset

CPU = Runtime(device="cpu")
STEPS = registry.TrainOptions(max_steps=2, batch_size=4, seed=1, loss=Loss.MSE, checkpoint_every=1)
SMALL = {"widths": (2, 4, 8), "latent": Latent.VECTOR}


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A "sim" dataset with an ae, two karnets (late and early fusion), a classifier and a waypoint run on
    it, and a "real" dataset (other frames) to fine-tune on."""
    root = tmp_path_factory.mktemp("finetune")
    sim = write_tiny_dataset(root / "sim", image_size=32, targets=True)
    real = write_tiny_dataset(root / "real", image_size=32, seed=5, targets=True)
    out = {"sim": sim, "real": real, "ae": root / "ae", "k": root / "k", "k_early": root / "k-early"}
    _run(registry.AutoencoderOptions(train=STEPS, **SMALL), sim, out["ae"])  # type: ignore[arg-type]
    for name, fusion in (("k", Fusion.LATE), ("k_early", Fusion.EARLY)):
        options = registry.KARNetOptions(train=STEPS, ae=out["ae"], fusion=fusion, state=StateForm.EGO)
        _run(options, sim, out[name])
    out["c"], out["wp"] = root / "c", root / "wp"
    _run(registry.ClassifierOptions(train=STEPS, karnet=out["k"]), sim, out["c"])
    _run(registry.WaypointOptions(train=STEPS, karnet=out["k"]), sim, out["wp"])
    return out


def _run(options: Any, data: Path, out: Path, resume: bool = False) -> None:
    job = registry.resolve(options, out, resume=resume)
    job.run(data, out, runtime=CPU, resume=resume, on_progress=None)


class _FirstStep(Exception):
    pass


def _first_weights(
    monkeypatch: pytest.MonkeyPatch, options: Any, data: Path, out: Path, resume: bool = False
) -> dict[str, Any]:
    """The model's state when the loop is about to take its first step (the run is stopped there)."""
    seen: dict[str, Any] = {}

    def capture(task: loop.Task, *_: Any, **__: Any) -> None:
        seen.update({k: v.detach().clone() for k, v in task.model.state_dict().items()})
        raise _FirstStep

    monkeypatch.setattr(loop, "train_one_epoch", capture)
    with pytest.raises(_FirstStep):
        _run(options, data, out, resume=resume)
    return seen


def _fine_tuned(stage: Stage, runs: dict[str, Path]) -> Any:
    """Options that fine-tune each stage's sim run on the real dataset; the heads on the real KARNet."""
    init = runs[{Stage.AE: "ae", Stage.KARNET: "k", Stage.CLASSIFIER: "c", Stage.WAYPOINTS: "wp"}[stage]]
    return {
        Stage.AE: registry.AutoencoderOptions(train=STEPS, init=init),
        Stage.KARNET: registry.KARNetOptions(train=STEPS, init=init),
        Stage.CLASSIFIER: registry.ClassifierOptions(train=STEPS, karnet=runs["k_real"], init=init),
        Stage.WAYPOINTS: registry.WaypointOptions(train=STEPS, karnet=runs["k_real"], init=init),
    }[stage], init


@pytest.fixture(scope="module")
def real_karnet(runs: dict[str, Path]) -> dict[str, Path]:
    """The sim KARNet (late fusion) fine-tuned on the real data: the frozen network of the fine-tuned heads."""
    runs["k_real"] = runs["k"].parent / "k-real"
    _run(registry.KARNetOptions(train=STEPS, init=runs["k"]), runs["real"], runs["k_real"])
    return runs


@pytest.mark.parametrize("stage", list(Stage))
def test_a_fine_tuned_run_starts_from_the_weights_of_the_run_given(
    stage: Stage, real_karnet: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    runs = real_karnet
    options, init = _fine_tuned(stage, runs)
    first = _first_weights(monkeypatch, options, runs["real"], tmp_path / "run")
    best = load_checkpoint(init)["model"]
    own = OWN_STATE[stage]
    starts = [k for k in first if not any(k == n or (n.endswith(".") and k.startswith(n)) for n in own)]
    assert starts and all(torch.equal(first[k], best[k]) for k in starts)
    if stage in (Stage.CLASSIFIER, Stage.WAYPOINTS):  # the frozen network is the --karnet given
        frozen = load_checkpoint(runs["k_real"])["model"]
        assert all(torch.equal(first[f"features.{k}"], v) for k, v in frozen.items())
        assert not torch.equal(first["feature_mean"], best["feature_mean"])  # scaled on its own features


def test_a_fine_tuned_run_records_the_run_and_dataset_it_started_from(
    real_karnet: dict[str, Path],
) -> None:
    runs = real_karnet
    record = json.loads((runs["k_real"] / "config.json").read_text())
    sim_version = read_run_config(runs["k"]).data.version_id
    assert record["config"]["init"] == {"run": str(runs["k"]), "version_id": sim_version}
    assert record["parents"] == {"init": str(runs["k"])}  # the autoencoder came with the KARNet
    assert record["dataset"]["version_id"] != sim_version
    assert "init" not in json.loads((runs["k"] / "config.json").read_text())["config"]  # bytes as before


def test_a_model_that_differs_from_the_init_run_is_refused_naming_the_field(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    ae = registry.AutoencoderOptions(train=STEPS, latent=Latent.SPATIAL, init=runs["ae"])
    with pytest.raises(RunError, match=r"--init .*/ae: its model differs from this run's in latent = 'vector' "
                       r"\(this run: 'spatial'\)"):  # fmt: skip
        _run(ae, runs["real"], tmp_path / "ae")
    karnet = registry.KARNetOptions(train=STEPS, fusion=Fusion.EARLY, init=runs["k"])
    with pytest.raises(RunError, match=r"in fusion = 'late' \(this run: 'early'\)"):
        _run(karnet, runs["real"], tmp_path / "k")
    classifier = registry.ClassifierOptions(train=STEPS, karnet=runs["k_early"], init=runs["c"])
    with pytest.raises(RunError, match=r"in karnet.fusion = 'late' \(this run: 'early'\)"):
        _run(classifier, runs["real"], tmp_path / "c")
    assert not (tmp_path / "k" / "config.json").exists()  # refused before the run folder was written


def test_init_must_be_a_run_of_the_same_stage(runs: dict[str, Path]) -> None:
    with pytest.raises(
        RunError, match=r"holds a `karnet` run, but --init needs the --out of `karnet train ae`"
    ):
        registry.AutoencoderOptions(train=STEPS, init=runs["k"]).resolve(None)


def test_a_karnet_given_ae_beside_init_takes_its_gru_from_init_and_its_autoencoder_from_ae(
    runs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    tuned_ae = tmp_path / "ae-real"
    _run(registry.AutoencoderOptions(train=STEPS, init=runs["ae"]), runs["real"], tuned_ae)
    options = registry.KARNetOptions(train=STEPS, ae=tuned_ae, init=runs["k"])
    seen = _first_weights(monkeypatch, options, runs["real"], tmp_path / "k-real")
    gru, autoencoder = load_checkpoint(runs["k"])["model"], load_checkpoint(tuned_ae)["model"]
    for key, value in seen.items():
        if key.startswith("autoencoder."):
            assert torch.equal(value, autoencoder[key.removeprefix("autoencoder.")]), key
        else:
            assert torch.equal(value, gru[key]), key
    assert any(not torch.equal(autoencoder[k], load_checkpoint(runs["ae"])["model"][k]) for k in autoencoder)


def test_a_karnet_resumed_before_its_first_checkpoint_still_starts_from_its_ae(
    runs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "stopped-early"
    options = registry.KARNetOptions(train=STEPS, ae=runs["ae"], init=runs["k"])
    _first_weights(monkeypatch, options, runs["real"], out)  # stopped before any step: no last.pt
    assert (out / "config.json").is_file() and not (out / "last.pt").exists()
    seen = _first_weights(monkeypatch, registry.KARNetOptions(train=STEPS), runs["real"], out, resume=True)
    autoencoder = load_checkpoint(runs["ae"])["model"]
    for key, value in autoencoder.items():
        assert torch.equal(seen[f"autoencoder.{key}"], value), key


def test_a_resumed_fine_tuned_run_continues_from_its_own_last_checkpoint(
    runs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    longer = registry.TrainOptions(max_steps=4, batch_size=4, seed=1, loss=Loss.MSE, checkpoint_every=2)
    options = registry.AutoencoderOptions(train=longer, init=runs["ae"])
    _run(options, runs["real"], tmp_path / "whole")
    job = registry.resolve(options, tmp_path / "stopped", resume=False)

    class Stop(Exception):
        pass

    def stop_at_3(event: loop.Progress) -> None:
        if event.step == 3:
            raise Stop

    with pytest.raises(Stop):
        job.run(runs["real"], tmp_path / "stopped", runtime=CPU, resume=False, on_progress=stop_at_3)
    loaded: list[Path] = []
    monkeypatch.setattr(loop, "load_init", lambda model, config: loaded.append(Path(config.init.run)))
    _run(registry.AutoencoderOptions(train=registry.TrainOptions()), runs["real"], tmp_path / "stopped", True)
    assert loaded == []  # the resume read last.pt, not the init run
    whole, resumed = (load_checkpoint(tmp_path / n, "last.pt")["model"] for n in ("whole", "stopped"))
    assert all(torch.equal(whole[k], resumed[k]) for k in whole)
    assert read_run_config(tmp_path / "stopped").init == read_run_config(tmp_path / "whole").init


def test_train_ae_init_on_the_command_line(runs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "ae"
    args = ["train", "ae", "--data", str(runs["real"]), "--out", str(out), "--init", str(runs["ae"])]
    result = CliRunner().invoke(app, [*args, "--max-steps", "1", "--batch-size", "4", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    config = read_run_config(out, expect=Stage.AE)
    assert config.model_of(AutoencoderConfig).widths == (2, 4, 8)  # the init run's model, not the paper's
    assert config.init is not None and config.parents == {"init": str(runs["ae"])}
    again = [*args[:5], str(tmp_path / "ae2"), "--init", str(runs["ae"]), "--latent", "spatial"]
    refused = CliRunner().invoke(app, [*again, "--max-steps", "1", "--batch-size", "4", "--device", "cpu"])
    assert refused.exit_code == 1 and "in latent = 'vector' (this run: 'spatial')" in refused.stderr
