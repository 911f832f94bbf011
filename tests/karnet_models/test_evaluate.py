"""Classifier evaluation: the metrics of a confusion matrix, and the report written to the run folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from karnet_models.autoencoder import AutoencoderConfig
from karnet_models.classifier import ClassifierInput
from karnet_models.errors import RunError, WindowError
from karnet_models.evaluate import classification_metrics, confusion_matrix, evaluate_classifier
from karnet_models.losses import Loss
from karnet_models.training.config import TrainConfig
from karnet_models.training.stages import Runtime, train_autoencoder, train_classifier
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
    report = evaluate_classifier(run, other, split="val", runtime=CPU)
    assert report["dataset_version_mismatch"] is True
    assert "the classifier was trained on" in report["warnings"][0]
    assert json.loads((run / "eval-val.json").read_text())["dataset_version_mismatch"] is True


def test_evaluation_refuses_runs_of_other_stages_and_unknown_splits(
    ekf_classifier: tuple[Path, Path], tmp_path: Path
) -> None:
    data, run = ekf_classifier
    with pytest.raises(WindowError, match="--split 'dev': use one of train, val, test"):
        evaluate_classifier(run, data, split="dev")
    config = TrainConfig(epochs=None, max_steps=1, batch_size=8, loss=Loss.MSE)
    train_autoencoder(
        data, tmp_path / "ae", train=config, model=AutoencoderConfig(widths=(2, 4, 8)), runtime=CPU
    )
    with pytest.raises(
        RunError, match="holds a `ae` run, but --model needs the --out of `karnet train classifier`"
    ):
        evaluate_classifier(tmp_path / "ae", data)
