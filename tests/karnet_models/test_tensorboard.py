"""TensorBoard events of a run: the metrics.csv rows as scalars named by what they measure, the pictures
and a classifier's confusion matrix as images, the config as hparams, optional."""

from __future__ import annotations

import csv
import dataclasses
import logging
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams.plugin_data_pb2 import HParamsPluginData

from karnet_models.autoencoder import AutoencoderConfig
from karnet_models.classifier import ClassifierConfig
from karnet_models.features import FeatureSet, SplitFeatures
from karnet_models.losses import Loss
from karnet_models.training.config import DataRef, RunConfig, Stage, TrainConfig
from karnet_models.training.loop import Progress, Select, StepResult, Task, fit
from karnet_models.training.stages import Runtime, train_autoencoder
from karnet_models.training.tensorboard import (
    CONFUSION_TAG,
    TB_DIR,
    Board,
    add_picture,
    flat_hparams,
    loss_name,
)
from karnet_models.windows import Normaliser

SMALL_AE = AutoencoderConfig(widths=(2, 4, 8))
CPU = Runtime(device="cpu")
CONFIG = TrainConfig(epochs=None, max_steps=7, batch_size=16, seed=3, loss=Loss.MSE, checkpoint_every=2)
NORMALISER = Normaliser(mean=(0.0,) * 8, std=(1.0,) * 8)


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.karnet_models.tiny_dataset import write_tiny_dataset

    return write_tiny_dataset(tmp_path_factory.mktemp("small") / "dataset", image_size=32)


def _events(run: Path) -> EventAccumulator:
    events = EventAccumulator(str(run / TB_DIR), size_guidance={"scalars": 0, "images": 0})
    events.Reload()
    return events


def _scalars(events: EventAccumulator, tag: str) -> list[tuple[int, float]]:
    return [(e.step, e.value) for e in events.Scalars(tag)]


def _csv(run: Path, phase: str, key: str) -> list[tuple[int, float]]:
    with (run / "metrics.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == phase and r[key]]
    return [(int(r["step"]), float(np.float32(r[key]))) for r in rows]  # events hold float32


def _hparams(events: EventAccumulator) -> HParamsPluginData:
    """The session-start record of the hparams plugin: the run's hparam values."""
    content = events.PluginTagToContent("hparams")["_hparams_/session_start_info"]
    return HParamsPluginData.FromString(content)


def test_a_tiny_run_writes_events_whose_loss_scalars_equal_metrics_csv(
    small_dataset: Path, tmp_path: Path
) -> None:
    run = tmp_path / "ae"
    train_autoencoder(small_dataset, run, train=CONFIG, model=SMALL_AE, runtime=CPU)
    events = _events(run)
    assert list((run / TB_DIR).glob("events.out.tfevents.*"))
    assert _scalars(events, "train/mse") == _csv(run, "train", "loss")  # --loss mse: tagged as what it is
    assert [s for s, _ in _scalars(events, "train/mse")] == list(range(1, 8))
    assert _scalars(events, "val/mse") == _csv(run, "val", "loss")
    assert "train/loss" not in events.Tags()["scalars"]
    assert _scalars(events, "lr") == _csv(run, "train", "lr")
    (frames,) = events.Images("frames")  # frames.png, at the last step
    assert frames.step == 7
    drawn = cv2.imread(str(run / "frames.png"))
    assert drawn is not None and (frames.height, frames.width) == drawn.shape[:2]


def test_a_resumed_run_has_events_without_the_steps_it_dropped(small_dataset: Path, tmp_path: Path) -> None:
    run = tmp_path / "ae"

    def stop_at_5(event: Progress) -> None:
        if event.step == 5:  # last.pt is at step 4: step 5 is logged, then dropped on resume
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_autoencoder(
            small_dataset, run, train=CONFIG, model=SMALL_AE, runtime=CPU, on_progress=stop_at_5
        )
    train_autoencoder(small_dataset, run, train=CONFIG, model=SMALL_AE, runtime=CPU, resume=True)
    events = _events(run)
    assert [s for s, _ in _scalars(events, "train/mse")] == list(range(1, 8))  # step 5 once
    assert _scalars(events, "train/mse") == _csv(run, "train", "loss")
    assert _scalars(events, "val/mse") == _csv(run, "val", "loss")
    assert _scalars(events, "hparams/best_mse") == [(7, min(v for _, v in _csv(run, "val", "loss")))]


def test_without_tensorboard_a_run_trains_and_says_how_to_enable_it(
    small_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # its import now raises ImportError
    run = tmp_path / "ae"
    with caplog.at_level(logging.INFO, logger="karnet_models.training.tensorboard"):
        train_autoencoder(
            small_dataset, run, train=dataclasses.replace(CONFIG, max_steps=2), model=SMALL_AE, runtime=CPU
        )
    hints = [r.getMessage() for r in caplog.records if 'pip install -e ".[tensorboard]"' in r.getMessage()]
    assert len(hints) == 1
    assert (run / "best.pt").is_file()
    assert not (run / TB_DIR).exists()


def test_classifier_scores_and_a_later_picture_reach_the_events(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    board = Board(run, fresh=True, loss="cross_entropy")
    row = {"step": "3", "phase": "val", "loss": "0.5", "accuracy": "0.75", "balanced_accuracy": "0.625",
           "macro_f1": "", "lr": "0.001"}  # fmt: skip
    board.row(row)
    board.close()
    picture = tmp_path / "waypoints.png"
    cv2.imwrite(str(picture), np.full((20, 30, 3), 128, np.uint8))
    add_picture(run, picture, 3)  # as train_waypoints does after the loop
    events = _events(run)
    assert _scalars(events, "val/cross_entropy") == [(3, 0.5)]
    assert _scalars(events, "val/balanced_accuracy") == [(3, 0.625)]
    assert _scalars(events, "val/accuracy") == [(3, 0.75)]
    assert "val/macro_f1" not in events.Tags()["scalars"]  # an empty cell is no score
    assert "lr" not in events.Tags()["scalars"]  # evaluations repeat the training rate
    (image,) = events.Images("waypoints")
    assert (image.step, image.height, image.width) == (3, 20, 30)


def test_a_fresh_board_removes_only_earlier_event_files(tmp_path: Path) -> None:
    folder = tmp_path / TB_DIR
    folder.mkdir()
    (folder / "events.out.tfevents.1.old").write_bytes(b"")
    (folder / "notes.txt").write_text("mine")
    Board(tmp_path, fresh=True).close()
    names = sorted(p.name for p in folder.iterdir())
    assert "events.out.tfevents.1.old" not in names
    assert "notes.txt" in names


def test_a_run_logs_its_config_as_hparams_in_its_own_event_file(small_dataset: Path, tmp_path: Path) -> None:
    run = tmp_path / "ae"
    train_autoencoder(small_dataset, run, train=CONFIG, model=SMALL_AE, runtime=CPU)
    events = _events(run)
    values = _hparams(events).session_start_info.hparams
    assert values["stage"].string_value == "ae"
    assert values["train.lr"].number_value == CONFIG.lr
    assert values["train.loss"].string_value == "mse"
    assert values["autoencoder.widths"].string_value == "[2, 4, 8]"
    assert "karnet.fusion" not in values  # another stage's model: null in config.json, no hparam
    val = _csv(run, "val", "loss")
    assert _scalars(events, "hparams/final_mse") == [(7, val[-1][1])]
    assert _scalars(events, "hparams/best_mse") == [(7, min(v for _, v in val))]
    assert all(p.is_file() for p in (run / TB_DIR).iterdir())  # no clock-named run beside it


@pytest.mark.parametrize(
    ("stage", "loss", "name"),
    [
        (Stage.AE, Loss.MSE, "mse"),
        (Stage.KARNET, Loss.MSSSIM, "msssim_loss"),
        (Stage.CLASSIFIER, Loss.MSSSIM, "cross_entropy"),
        (Stage.WAYPOINTS, Loss.MSSSIM, "l1"),
    ],
)
def test_the_loss_tag_names_what_each_stage_minimises(stage: Stage, loss: Loss, name: str) -> None:
    from karnet_models.training.config import MODEL_CONFIGS

    config = RunConfig(
        stage=stage,
        train=dataclasses.replace(CONFIG, loss=loss),
        data=DataRef(path="x", version_id="v", recipe_id="r", normaliser=NORMALISER),
        model=MODEL_CONFIGS[stage](),
    )
    assert loss_name(config) == name


def test_flat_hparams_dots_nested_keys_writes_lists_as_json_and_drops_nulls() -> None:
    config = {
        "stage": "ae",
        "train": {"lr": 0.001, "max_steps": None, "resume": False},
        "ae": {"widths": [2, 4]},
    }
    assert flat_hparams(config) == {
        "stage": "ae", "train.lr": 0.001, "train.resume": False, "ae.widths": "[2, 4]"
    }  # fmt: skip


class _Scripted(torch.nn.Module):
    """A classifier whose validations return scripted (loss, predictions)."""

    def __init__(self, script: list[tuple[float, list[int]]]) -> None:
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.script = iter(script)


def _scripted_step(model: torch.nn.Module, batch: dict[str, torch.Tensor]) -> StepResult:
    labels = batch["label"]
    assert isinstance(model, _Scripted)
    if model.training:
        return StepResult((model.weight**2).sum() + 1.0, len(labels))
    loss, predicted = next(model.script)
    return StepResult(torch.tensor(loss), len(labels), None, torch.tensor(predicted), labels)


def test_a_classifier_logs_cross_entropy_and_the_confusion_matrix_of_best_pt(tmp_path: Path) -> None:
    labels = torch.tensor([0, 0, 1, 1])
    script = [(1.0, [0, 0, 0, 0]), (0.8, [0, 0, 1, 1]), (0.5, [1, 1, 1, 1])]  # BA 0.5, 1.0 (best), 0.5
    features = SplitFeatures("val", torch.zeros(4, 1), labels)
    config = RunConfig(
        stage=Stage.CLASSIFIER,
        train=TrainConfig(epochs=None, max_steps=3, batch_size=4, eval_every=1),
        data=DataRef(path="x", version_id="v", recipe_id="r", normaliser=NORMALISER),
        model=ClassifierConfig(in_features=1),
    )
    model = _Scripted(script)
    task = Task(
        config, model, list(model.parameters()), _scripted_step, FeatureSet(features, where="t"),
        FeatureSet(features, where="v"), select=Select.BALANCED_ACCURACY,
    )  # fmt: skip
    run = tmp_path / "run"
    fit(task, run, device=torch.device("cpu"))
    events = _events(run)
    assert [v for _, v in _scalars(events, "val/cross_entropy")] == [1.0, pytest.approx(0.8), 0.5]
    assert "train/cross_entropy" in events.Tags()["scalars"]
    assert _scalars(events, "hparams/best_balanced_accuracy") == [(3, 1.0)]
    (image,) = events.Images(CONFUSION_TAG)
    assert image.step == 2  # best.pt's evaluation
    best = torch.load(run / "best.pt", weights_only=True)["position"]
    matrix = np.array(best["best_confusion"]).reshape(9, 9)
    assert (matrix[0, 0], matrix[1, 1], matrix.sum()) == (2, 2, 4)
