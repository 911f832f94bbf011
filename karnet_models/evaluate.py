"""Scoring a trained classifier on a dataset split.

`evaluate_classifier` writes `eval-<split>.json` and `confusion-<split>.png` into the classifier's run
folder and returns the same report. It checks the dataset's version id against the one the classifier
was trained on and records a mismatch (the CLI also warns on stderr); it never refuses to score.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from karnet_data.config import canonical_json
from karnet_data.format.dataset import open_dataset
from karnet_data.format.schema import NUM_CLASSES, SPLITS
from karnet_data.stages.actions import class_table
from karnet_models.classifier import ActionClassifier, ClassifierConfig, ClassifierInput
from karnet_models.errors import WindowError
from karnet_models.training.config import BEST_CHECKPOINT, Stage
from karnet_models.training.loop import loader, resolve_device
from karnet_models.training.run_folder import load_checkpoint, load_weights, read_run_config
from karnet_models.training.stages import Runtime
from karnet_models.windows import WindowBatches, WindowDataset

IntArray = npt.NDArray[np.int64]


def confusion_matrix(true: IntArray, predicted: IntArray, num_classes: int = NUM_CLASSES) -> IntArray:
    """Counts: rows are true classes, columns predicted classes."""
    matrix = np.zeros((num_classes, num_classes), dtype=np.int64)
    np.add.at(matrix, (true, predicted), 1)
    return matrix


def classification_metrics(matrix: IntArray) -> dict[str, Any]:
    """Accuracy, balanced accuracy, macro F1 and per-class precision and recall of a confusion matrix.

    As scikit-learn defines them: balanced accuracy is the mean recall over classes that occur; macro F1
    averages over classes that occur or are predicted, a class never predicted has precision 0 there.
    Per-class precision (recall) is None for a class never predicted (never present).
    """
    tp = np.diag(matrix).astype(np.float64)
    support = matrix.sum(axis=1)
    predicted = matrix.sum(axis=0)
    total = int(matrix.sum())
    precision = [float(tp[k] / predicted[k]) if predicted[k] else None for k in range(len(tp))]
    recall = [float(tp[k] / support[k]) if support[k] else None for k in range(len(tp))]
    f1 = []
    for k in range(len(tp)):
        if support[k] or predicted[k]:
            p, r = precision[k] or 0.0, recall[k] or 0.0
            f1.append(2 * p * r / (p + r) if p + r else 0.0)
    present = [r for r in recall if r is not None]
    return {
        "accuracy": float(tp.sum() / total) if total else 0.0,
        "balanced_accuracy": float(np.mean(present)) if present else 0.0,
        "macro_f1": float(np.mean(f1)) if f1 else 0.0,
        "precision": precision,
        "recall": recall,
        "support": support.tolist(),
        "confusion_matrix": matrix.tolist(),
        "windows": total,
    }


@torch.no_grad()
def predict(
    model: ActionClassifier, windows: WindowDataset, *, batch_size: int, workers: int
) -> tuple[IntArray, IntArray]:
    """(true, predicted) class of every window, in order."""
    device = next(model.parameters()).device
    batches = WindowBatches(windows.groups(), batch_size, seed=0, shuffle=False)
    true, predicted = [], []
    model.eval()
    for batch in loader(windows, batches, workers, device):
        frames = batch["frames"].to(device).float().div_(255.0)
        logits = model(frames, batch["state_c"].to(device), batch["state_p"].to(device))
        true.append(batch["label"].numpy())
        predicted.append(logits.argmax(dim=1).cpu().numpy())
    return np.concatenate(true).astype(np.int64), np.concatenate(predicted).astype(np.int64)


def evaluate_classifier(
    model_dir: Path,
    data: Path,
    *,
    split: str = "test",
    batch_size: int = 64,
    runtime: Runtime | None = None,
) -> dict[str, Any]:
    """Score the classifier run `model_dir` on `split` of the dataset `data`; write and return the report."""
    runtime = runtime or Runtime()
    if split not in SPLITS:
        raise WindowError(f"--split {split!r}: use one of {', '.join(SPLITS)}")
    config = read_run_config(model_dir, expect=Stage.CLASSIFIER, flag="--model")
    dataset = open_dataset(data)
    classifier = config.classifier or ClassifierConfig()
    model = ActionClassifier(classifier)
    load_weights(model, load_checkpoint(model_dir, BEST_CHECKPOINT), model_dir)
    model.to(resolve_device(runtime.device))
    windows = WindowDataset(
        dataset,
        split,
        window=config.train.window,
        normaliser=config.data.normaliser,
        images=classifier.input is not ClassifierInput.EKF,
    )
    windows.require(1, "evaluation")
    true, predicted = predict(model, windows, batch_size=batch_size, workers=runtime.workers)
    matrix = confusion_matrix(true, predicted, classifier.num_classes)
    warnings = []
    mismatch = dataset.version_id != config.data.version_id
    if mismatch:
        warnings.append(
            f"{data} is dataset version {dataset.version_id[:12]}, the classifier was trained on "
            f"{config.data.version_id[:12]} ({config.data.path}); the scores may not be comparable"
        )
    report: dict[str, Any] = {
        "split": split,
        "model": str(model_dir),
        "checkpoint": BEST_CHECKPOINT,
        "input": str(classifier.input),
        "dataset": {"path": str(data), "version_id": dataset.version_id, "recipe_id": dataset.recipe_id},
        "trained_on": {"version_id": config.data.version_id, "recipe_id": config.data.recipe_id},
        "dataset_version_mismatch": mismatch,
        "warnings": warnings,
        "class_labels": [str(row["label"]) for row in class_table()],
        **classification_metrics(matrix),
    }
    (model_dir / f"eval-{split}.json").write_text(canonical_json(report))
    from karnet_models.plots import confusion

    title = f"{split}: accuracy {report['accuracy']:.3f}, balanced {report['balanced_accuracy']:.3f}"
    confusion(matrix, report["class_labels"], model_dir / f"confusion-{split}.png", title=title)
    return report
