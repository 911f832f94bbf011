"""Classifier evaluation: the metrics of a confusion matrix, and the report written to the run folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from karnet_models.autoencoder import AutoencoderConfig
from karnet_models.classifier import ClassifierConfig, ClassifierInput
from karnet_models.errors import RunError, WindowError
from karnet_models.evaluate import evaluate_classifier
from karnet_models.features import FeatureSet, SplitFeatures
from karnet_models.losses import Loss
from karnet_models.metrics import classification_metrics, confusion_matrix
from karnet_models.training.config import DataRef, RunConfig, Stage, TrainConfig
from karnet_models.training.loop import Select, StepResult, Task, fit
from karnet_models.training.stages import Runtime, train_autoencoder, train_classifier
from karnet_models.windows import Normaliser
from tests.karnet_models.tiny_dataset import write_tiny_dataset

CPU = Runtime(device="cpu")


def test_confusion_matrix_counts_true_rows_against_predicted_columns() -> None:
    matrix = confusion_matrix(np.array([0, 0, 1, 2, 2, 2]), np.array([0, 1, 1, 2, 2, 0]), num_classes=3)
    assert matrix.tolist() == [[1, 1, 0], [0, 1, 0], [1, 0, 2]]


def test_metrics_of_a_confusion_matrix_match_hand_computed_values() -> None:
    # true 0: 2 windows, 1: 1, 2: 3, 3: none, but predicted once
    matrix = np.array([[1, 1, 0, 0], [0, 1, 0, 0], [1, 0, 1, 1], [0, 0, 0, 0]])
    m = classification_metrics(matrix)
    assert m["accuracy"] == pytest.approx(3 / 6)
    assert m["precision"] == pytest.approx([1 / 2, 1 / 2, 1.0, 0.0])
    assert m["recall"][:3] == pytest.approx([1 / 2, 1.0, 1 / 3]) and m["recall"][3] is None
    assert m["balanced_accuracy"] == pytest.approx((1 / 2 + 1 + 1 / 3) / 3)  # classes that occur
    f1 = [2 * 0.25 / 1.0, 2 * 0.5 / 1.5, 2 * (1 / 3) / (4 / 3), 0.0]  # class 3: predicted, never true
    assert m["macro_f1"] == pytest.approx(sum(f1) / 4)
    assert m["support"] == [2, 1, 3, 0]


def test_a_class_never_predicted_has_no_precision() -> None:
    m = classification_metrics(np.array([[2, 0], [1, 0]]))
    assert m["precision"] == [pytest.approx(2 / 3), None]
    assert m["macro_f1"] == pytest.approx((2 * (2 / 3) * 1 / (2 / 3 + 1) + 0.0) / 2)


@pytest.fixture(scope="module")
def ekf_classifier(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A classifier on the EKF states alone: no images to decode, so it trains in a blink."""
    root = tmp_path_factory.mktemp("eval")
    data = write_tiny_dataset(root / "dataset", image_size=32)
    config = TrainConfig(epochs=None, max_steps=3, batch_size=8, seed=1, loss=Loss.MSE)
    train_classifier(data, root / "c", karnet=None, input=ClassifierInput.EKF, train=config, runtime=CPU)
    return data, root / "c"


def test_evaluation_writes_the_report_and_the_confusion_picture(ekf_classifier: tuple[Path, Path]) -> None:
    data, run = ekf_classifier
    report = evaluate_classifier(run, data, split="test", runtime=CPU)
    matrix = np.array(report["confusion_matrix"])
    assert matrix.shape == (9, 9)
    assert report["windows"] == matrix.sum() == 13
    assert report["accuracy"] == pytest.approx(np.trace(matrix) / matrix.sum())
    assert report["dataset_version_mismatch"] is False and report["warnings"] == []
    assert json.loads((run / "eval-test.json").read_text())["accuracy"] == report["accuracy"]
    assert (run / "confusion-test.png").stat().st_size > 0
    assert len(report["precision"]) == len(report["recall"]) == 9


def test_evaluation_on_another_dataset_version_records_a_warning(
    ekf_classifier: tuple[Path, Path], tmp_path: Path
) -> None:
    _, run = ekf_classifier
    other = write_tiny_dataset(tmp_path / "other", image_size=32, seed=7)
    report = evaluate_classifier(run, other, split="val", runtime=CPU)  # format 1's name, an alias
    assert report["dataset_version_mismatch"] is True
    assert "the classifier was trained on" in report["warnings"][0]
    assert json.loads((run / "eval-validation.json").read_text())["dataset_version_mismatch"] is True


def test_evaluation_refuses_runs_of_other_stages_and_unknown_splits(
    ekf_classifier: tuple[Path, Path], tmp_path: Path
) -> None:
    data, run = ekf_classifier
    with pytest.raises(WindowError, match="--split 'dev': use one of train, validation, test"):
        evaluate_classifier(run, data, split="dev")
    config = TrainConfig(epochs=None, max_steps=1, batch_size=8, loss=Loss.MSE)
    train_autoencoder(
        data, tmp_path / "ae", train=config, model=AutoencoderConfig(widths=(2, 4, 8)), runtime=CPU
    )
    with pytest.raises(
        RunError, match="holds a `ae` run, but --model needs the --out of `karnet train classifier`"
    ):
        evaluate_classifier(tmp_path / "ae", data)


def test_the_report_has_the_headline_scores_the_majority_row_and_each_windows_prediction(
    ekf_classifier: tuple[Path, Path],
) -> None:
    data, run = ekf_classifier
    report = evaluate_classifier(run, data, split="test", runtime=CPU)
    assert report["state"] == "paper"
    assert len(report["true"]) == len(report["predicted"]) == report["windows"]
    matrix = confusion_matrix(np.array(report["true"]), np.array(report["predicted"]))
    assert classification_metrics(matrix)["balanced_accuracy"] == report["balanced_accuracy"]
    majority = report["majority_class"]
    true = np.array(report["true"])
    assert majority["accuracy"] == pytest.approx(float(np.mean(true == majority["class"])))
    assert majority["balanced_accuracy"] == pytest.approx(1 / len(set(report["true"])))
    assert (run / "features-test.pt").is_file() and (run / "features-train.pt").is_file()
    record = json.loads((run / "config.json").read_text())["config"]
    assert record["classifier"]["class_weights"] == "balanced"


class _Scripted(torch.nn.Module):
    """A model whose validations return scripted (loss, predictions): selection is all that is tested."""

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


@pytest.mark.parametrize(("select", "best_step"), [(Select.BALANCED_ACCURACY, 3), (Select.LOSS, 2)])
def test_best_checkpoint_follows_the_tasks_validation_score(
    tmp_path: Path, select: Select, best_step: int
) -> None:
    labels = torch.tensor([0, 0, 1, 1])
    script = [(1.0, [0, 0, 0, 0]), (0.5, [1, 1, 1, 1]), (0.8, [0, 0, 1, 1])]  # BA 0.5, 0.5, 1.0
    features = SplitFeatures("val", torch.zeros(4, 1), labels)
    normaliser = Normaliser(mean=(0.0,) * 8, std=(1.0,) * 8)
    train = TrainConfig(epochs=None, max_steps=3, batch_size=4, eval_every=1)
    config = RunConfig(
        stage=Stage.CLASSIFIER,
        train=train,
        data=DataRef(path="x", version_id="v", recipe_id="r", normaliser=normaliser),
        model=ClassifierConfig(in_features=1),
    )
    model = _Scripted(script)
    task = Task(
        config, model, list(model.parameters()), _scripted_step, FeatureSet(features, where="t"),
        FeatureSet(features, where="v"), select=select,
    )  # fmt: skip
    result = fit(task, tmp_path / "run", device=torch.device("cpu"))
    best = torch.load(tmp_path / "run" / "best.pt", weights_only=True)
    assert best["position"]["step"] == best_step
    assert result.best_score == (1.0 if select is Select.BALANCED_ACCURACY else None)
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()
    assert sum(",val," in row for row in rows) == 3  # every step (eval_every 1), not once per epoch
