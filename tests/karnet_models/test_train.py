"""The shared training loop: run folders, checkpoints, resume, and the errors that name the fix."""

from __future__ import annotations

import csv
import json
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from karnet_data.errors import ConfigError, DatasetError
from karnet_models.autoencoder import Autoencoder, AutoencoderConfig
from karnet_models.classifier import ClassifierConfig, ClassifierInput
from karnet_models.errors import RunError, WindowError
from karnet_models.karnet import Fusion, KARNetConfig
from karnet_models.losses import Loss
from karnet_models.training.config import RunConfig, Stage, TrainConfig
from karnet_models.training.loop import Progress
from karnet_models.training.registry import build_model
from karnet_models.training.run_folder import load_checkpoint, load_weights, read_run_config
from karnet_models.training.stages import Runtime, train_autoencoder, train_classifier, train_karnet
from tests.karnet_models.tiny_dataset import EpisodeSpec

SMALL_AE = AutoencoderConfig(widths=(2, 4, 8))  # 32x32 frames: the loop, not the paper's sizes
CPU = Runtime(device="cpu")


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.karnet_models.tiny_dataset import write_tiny_dataset

    return write_tiny_dataset(tmp_path_factory.mktemp("small") / "dataset", image_size=32)


def _config(**overrides: object) -> TrainConfig:
    base = {
        "epochs": None,
        "max_steps": 7,
        "batch_size": 16,
        "seed": 3,
        "loss": Loss.MSE,
        "checkpoint_every": 2,
    }
    return TrainConfig(**{**base, **overrides})  # type: ignore[arg-type]


class _Stop(Exception):
    pass


def _stop_after(step: int) -> Callable[[Progress], None]:
    def report(event: Progress) -> None:
        if event.step == step:
            raise _Stop  # like a kill: no cleanup, the last checkpoint is what survives

    return report


def _metrics(run: Path) -> list[dict[str, str]]:
    with (run / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def test_a_run_stopped_and_resumed_ends_with_the_weights_of_one_that_never_stopped(
    small_dataset: Path, tmp_path: Path
) -> None:
    # 60 train frames / 16 = 3 steps an epoch: 7 steps cross two epoch ends; the stop at step 5
    # leaves last.pt at step 4, one step into epoch 1
    config = _config()
    straight = train_autoencoder(small_dataset, tmp_path / "a", train=config, model=SMALL_AE, runtime=CPU)
    with pytest.raises(_Stop):
        train_autoencoder(
            small_dataset,
            tmp_path / "b",
            train=config,
            model=SMALL_AE,
            runtime=CPU,
            on_progress=_stop_after(5),
        )
    assert torch.load(tmp_path / "b/last.pt", weights_only=True)["position"]["step"] == 4
    resumed = train_autoencoder(
        small_dataset, tmp_path / "b", train=config, model=SMALL_AE, runtime=CPU, resume=True
    )
    assert (straight.steps, straight.epochs) == (resumed.steps, resumed.epochs) == (7, 2)
    a = torch.load(tmp_path / "a/last.pt", weights_only=True)
    b = torch.load(tmp_path / "b/last.pt", weights_only=True)
    for name, tensor in a["model"].items():
        assert torch.equal(tensor, b["model"][name]), name
    assert a["optimizer"]["state"][0]["exp_avg"].equal(b["optimizer"]["state"][0]["exp_avg"])
    assert [r["loss"] for r in _metrics(tmp_path / "a")] == [r["loss"] for r in _metrics(tmp_path / "b")]


def test_a_run_stopped_before_its_first_checkpoint_resumes_from_the_start(
    small_dataset: Path, tmp_path: Path
) -> None:
    config = _config(max_steps=2, checkpoint_every=10)
    with pytest.raises(_Stop):
        train_autoencoder(small_dataset, tmp_path / "b", train=config, model=SMALL_AE, runtime=CPU,
                          on_progress=_stop_after(1))  # fmt: skip
    assert not (tmp_path / "b/last.pt").exists()
    train_autoencoder(small_dataset, tmp_path / "b", train=config, model=SMALL_AE, runtime=CPU, resume=True)
    train_autoencoder(small_dataset, tmp_path / "a", train=config, model=SMALL_AE, runtime=CPU)
    a, b = (torch.load(tmp_path / f"{r}/last.pt", weights_only=True)["model"] for r in "ab")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [r["step"] for r in _metrics(tmp_path / "b")] == ["1", "2", "2"]  # two steps and one evaluation


def test_epochs_evaluate_at_each_end_and_the_cosine_ends_at_lr_final(
    small_dataset: Path, tmp_path: Path
) -> None:
    result = train_autoencoder(small_dataset, tmp_path / "ae", train=_config(epochs=2, max_steps=None),
                               model=SMALL_AE, runtime=CPU)  # fmt: skip
    rows = _metrics(tmp_path / "ae")
    assert (result.steps, result.epochs) == (6, 2)  # 60 train frames // 16 = 3 steps an epoch
    assert [(r["step"], r["epoch"]) for r in rows if r["phase"] == "val"] == [("3", "0"), ("6", "1")]
    train = [r for r in rows if r["phase"] == "train"]
    assert float(train[0]["lr"]) < 1e-3 and float(train[-1]["lr"]) == pytest.approx(1e-5)
    assert result.best_loss == min(float(r["loss"]) for r in rows if r["phase"] == "val")


def test_checkpoints_load_with_weights_only_and_hold_what_a_resume_needs(
    small_dataset: Path, tmp_path: Path
) -> None:
    train_autoencoder(small_dataset, tmp_path / "ae", train=_config(max_steps=2), model=SMALL_AE, runtime=CPU)
    for name in ("last.pt", "best.pt"):
        checkpoint = torch.load(tmp_path / "ae" / name, weights_only=True)
        assert {"model", "optimizer", "scheduler", "position", "rng", "config"} <= set(checkpoint)
        model = Autoencoder(SMALL_AE)
        model.load_state_dict(checkpoint["model"])
    assert checkpoint["position"]["step"] == 2
    assert checkpoint["config"]["train"]["max_steps"] == 2


def test_run_folder_records_stage_config_dataset_and_parents(small_dataset: Path, tmp_path: Path) -> None:
    train_autoencoder(small_dataset, tmp_path / "ae", train=_config(max_steps=1), model=SMALL_AE, runtime=CPU)
    train_karnet(small_dataset, tmp_path / "k", ae=tmp_path / "ae", fusion=Fusion.LATE, train=_config(max_steps=1, batch_size=4), runtime=CPU)  # fmt: skip
    record = json.loads((tmp_path / "k/config.json").read_text())
    manifest = json.loads((small_dataset / "meta/manifest.json").read_text())
    assert record["stage"] == "karnet"
    assert record["dataset"]["version_id"] == manifest["version_id"]
    assert record["dataset"]["recipe_id"] == "tiny-recipe-0"
    assert record["parents"] == {"ae": str(tmp_path / "ae")}
    assert record["config"]["karnet"]["fusion"] == "late"
    assert record["config"]["karnet"]["autoencoder"]["widths"] == [2, 4, 8]
    assert {p.name for p in (tmp_path / "k").iterdir()} >= {
        "config.json", "metrics.csv", "last.pt", "best.pt", "loss.png", "frames.png"
    }  # fmt: skip
    config = read_run_config(tmp_path / "k", expect=Stage.KARNET)
    assert isinstance(config, RunConfig) and config.model_of(KARNetConfig).fusion is Fusion.LATE
    model = build_model(config)
    load_weights(model, load_checkpoint(tmp_path / "k"), tmp_path / "k")


def test_karnet_starts_from_the_autoencoder_weights_it_was_given(small_dataset: Path, tmp_path: Path) -> None:
    train_autoencoder(small_dataset, tmp_path / "ae", train=_config(max_steps=1), model=SMALL_AE, runtime=CPU)
    ae = load_checkpoint(tmp_path / "ae")["model"]
    # zero steps are not allowed; one step with lr ~0 keeps the weights where they started
    train_karnet(small_dataset, tmp_path / "k", ae=tmp_path / "ae", fusion=Fusion.NONE,
                 train=_config(max_steps=1, batch_size=4, lr=1e-30, lr_final=0.0), runtime=CPU)  # fmt: skip
    karnet = load_checkpoint(tmp_path / "k")["model"]
    for name, tensor in ae.items():
        if "running" not in name and "num_batches" not in name:  # BatchNorm statistics move in train mode
            torch.testing.assert_close(karnet[f"autoencoder.{name}"], tensor)


def test_classifier_trains_on_a_frozen_karnet_and_on_baselines(small_dataset: Path, tmp_path: Path) -> None:
    train_autoencoder(small_dataset, tmp_path / "ae", train=_config(max_steps=1), model=SMALL_AE, runtime=CPU)
    small = _config(max_steps=2, batch_size=4)
    train_karnet(
        small_dataset, tmp_path / "k", ae=tmp_path / "ae", fusion=Fusion.EARLY, train=small, runtime=CPU
    )
    frozen = load_checkpoint(tmp_path / "k")["model"]
    for kind in ClassifierInput:
        run = tmp_path / f"c-{kind}"
        karnet = None if kind is ClassifierInput.EKF else tmp_path / "k"
        train_classifier(small_dataset, run, karnet=karnet, input=kind, train=small, runtime=CPU)
        config = read_run_config(run, expect=Stage.CLASSIFIER)
        assert config.model_of(ClassifierConfig).input is kind
        checkpoint = load_checkpoint(run)
        weights = checkpoint["model"]
        if kind is not ClassifierInput.EKF:
            for name, tensor in frozen.items():
                assert torch.equal(weights[f"features.{name}"], tensor), name  # BatchNorm stats too
        # the optimiser moves the head and, on this early-fusion KARNet, its state-alone branch (4 layers)
        branches = 2 if kind is ClassifierInput.KARNET else 1
        assert len(checkpoint["optimizer"]["param_groups"][0]["params"]) == branches * 8
        rows = [r for r in _metrics(run) if r["phase"] == "val"]
        assert rows and 0.0 <= float(rows[-1]["accuracy"]) <= 1.0


def test_a_parent_run_of_the_wrong_stage_names_the_run_to_pass(small_dataset: Path, tmp_path: Path) -> None:
    train_autoencoder(small_dataset, tmp_path / "ae", train=_config(max_steps=1), model=SMALL_AE, runtime=CPU)
    with pytest.raises(
        RunError, match=r"holds a `ae` run, but --karnet needs the --out of `karnet train karnet`"
    ):
        train_classifier(small_dataset, tmp_path / "c", karnet=tmp_path / "ae", train=_config(), runtime=CPU)
    with pytest.raises(
        RunError, match=r"not a run folder \(no config.json\); pass to --ae the --out of `karnet train ae`"
    ):
        train_karnet(
            small_dataset, tmp_path / "k", ae=tmp_path, fusion=Fusion.EARLY, train=_config(), runtime=CPU
        )
    with pytest.raises(RunError, match="--ae is required"):
        train_karnet(
            small_dataset, tmp_path / "k", ae=None, fusion=Fusion.EARLY, train=_config(), runtime=CPU
        )
    with pytest.raises(RunError, match="--input karnet needs --karnet"):
        train_classifier(small_dataset, tmp_path / "c", karnet=None, train=_config(), runtime=CPU)


def test_resuming_with_another_fusion_mode_is_refused(small_dataset: Path, tmp_path: Path) -> None:
    train_autoencoder(small_dataset, tmp_path / "ae", train=_config(max_steps=1), model=SMALL_AE, runtime=CPU)
    small = _config(max_steps=1, batch_size=4)
    train_karnet(
        small_dataset, tmp_path / "k", ae=tmp_path / "ae", fusion=Fusion.EARLY, train=small, runtime=CPU
    )
    with pytest.raises(RunError, match=r"started with karnet.fusion = 'early' \(asked 'late'\).*new --out"):
        train_karnet(
            small_dataset, tmp_path / "k", ae=None, fusion=Fusion.LATE, train=small, runtime=CPU, resume=True
        )


def test_a_checkpoint_that_does_not_fit_the_model_is_a_one_line_error(
    small_dataset: Path, tmp_path: Path
) -> None:
    train_autoencoder(small_dataset, tmp_path / "ae", train=_config(max_steps=1), model=SMALL_AE, runtime=CPU)
    with pytest.raises(RunError, match="checkpoint does not fit this model"):
        load_weights(
            Autoencoder(AutoencoderConfig(widths=(2, 4))), load_checkpoint(tmp_path / "ae"), tmp_path / "ae"
        )


def test_an_existing_run_needs_resume_and_a_resume_needs_a_run(small_dataset: Path, tmp_path: Path) -> None:
    with pytest.raises(RunError, match="nothing to resume"):
        train_autoencoder(small_dataset, tmp_path / "ae", train=_config(max_steps=1), model=SMALL_AE, runtime=CPU,
                          resume=True)  # fmt: skip
    train_autoencoder(small_dataset, tmp_path / "ae", train=_config(max_steps=1), model=SMALL_AE, runtime=CPU)
    with pytest.raises(RunError, match="already holds a run; pass --resume"):
        train_autoencoder(
            small_dataset, tmp_path / "ae", train=_config(max_steps=1), model=SMALL_AE, runtime=CPU
        )
    with pytest.raises(
        RunError, match=r"cannot resume, the run was started with train.lr = 0.001 \(asked 0.01\)"
    ):
        train_autoencoder(small_dataset, tmp_path / "ae", train=_config(max_steps=1, lr=0.01), model=SMALL_AE,
                          runtime=CPU, resume=True)  # fmt: skip


def test_a_dataset_too_small_for_one_batch_is_refused(
    make_dataset: Callable[..., Path], tmp_path: Path
) -> None:
    path = make_dataset(episodes=(EpisodeSpec("short", (("train", 5), ("validation", 2))),), image_size=32)
    with pytest.raises(WindowError, match=r"train split has 5 window\(s\).*needs 16.*smaller --batch-size"):
        train_autoencoder(path, tmp_path / "ae", train=_config(), model=SMALL_AE, runtime=CPU)
    assert not (tmp_path / "ae").exists()  # nothing written before the check


def test_not_a_dataset_and_bad_options_are_errors(tmp_path: Path, small_dataset: Path) -> None:
    with pytest.raises(DatasetError, match="not a karnet dataset"):
        train_autoencoder(tmp_path, tmp_path / "ae", train=_config(), runtime=CPU)
    with pytest.raises(DatasetError, match=r"frames are 32x32 with 1 channel.*takes 256x256"):
        train_autoencoder(small_dataset, tmp_path / "ae", train=_config(), runtime=CPU)  # the paper's AE
    with pytest.raises(ConfigError, match="--epochs or --max-steps"):
        TrainConfig(epochs=None, max_steps=None)
    with pytest.raises(ConfigError, match="--batch-size must be at least 1"):
        TrainConfig(batch_size=0)


def test_an_autoencoder_for_smaller_frames_reads_resized_frames_and_starts_at_their_mean(
    small_dataset: Path, tmp_path: Path
) -> None:
    from karnet_data.format.dataset import open_dataset
    from karnet_models.autoencoder import Latent
    from karnet_models.quality import mean_train_frame

    model = AutoencoderConfig(widths=(4, 8), latent=Latent.SPATIAL, latent_dim=32)  # 16 px from 32 px frames
    train_autoencoder(small_dataset, tmp_path / "ae", train=_config(max_steps=1), model=model, runtime=CPU)
    recorded = json.loads((tmp_path / "ae/config.json").read_text())["config"]["autoencoder"]
    assert (recorded["image_size"], recorded["latent"], recorded["mean_offset"]) == (16, "spatial", True)
    mean = mean_train_frame(open_dataset(small_dataset), 16).clamp(0.01, 0.99)
    stored = load_checkpoint(tmp_path / "ae", "last.pt")["model"]["mean_logit"]
    torch.testing.assert_close(stored[0], torch.log(mean / (1 - mean)))  # buffers do not train


def test_karnet_records_the_state_form_it_was_fed(small_dataset: Path, tmp_path: Path) -> None:
    from karnet_models.windows import StateForm

    train_autoencoder(small_dataset, tmp_path / "ae", train=_config(max_steps=1), model=SMALL_AE, runtime=CPU)
    kwargs = {"ae": tmp_path / "ae", "fusion": Fusion.LATE, "runtime": CPU}
    train_karnet(small_dataset, tmp_path / "k", state=StateForm.EGO, train=_config(max_steps=1, batch_size=4),
                 **kwargs)  # type: ignore[arg-type]  # fmt: skip
    config = read_run_config(tmp_path / "k", expect=Stage.KARNET)
    assert config.model_of(KARNetConfig).state is StateForm.EGO
    assert config.data.normaliser.state is StateForm.EGO
    with pytest.raises(RunError, match=r"karnet.state = 'ego' \(asked 'paper'\)"):
        train_karnet(small_dataset, tmp_path / "k", train=_config(max_steps=1, batch_size=4), resume=True,
                     **kwargs)  # type: ignore[arg-type]  # fmt: skip
