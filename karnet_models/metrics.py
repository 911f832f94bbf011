"""Scores of a classifier from its confusion matrix, and the class weights of its loss.

Here (below the training loop) so that model selection during training and the final evaluation
compute balanced accuracy and macro F1 with the same code.
"""

from __future__ import annotations

import enum
from typing import Any

import numpy as np
import numpy.typing as npt

from karnet_data.format.schema import NUM_CLASSES

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]


class ClassWeights(enum.StrEnum):
    """`balanced`: weight_c = N / (K n_c) on the train split (K = classes present there); `none`: all 1."""

    BALANCED = "balanced"
    NONE = "none"


def confusion_matrix(true: IntArray, predicted: IntArray, num_classes: int = NUM_CLASSES) -> IntArray:
    """Counts: rows are true classes, columns predicted classes."""
    matrix = np.zeros((num_classes, num_classes), dtype=np.int64)
    np.add.at(matrix, (true, predicted), 1)
    return matrix


def class_weights(labels: IntArray, kind: ClassWeights, num_classes: int = NUM_CLASSES) -> FloatArray:
    """Per-class loss weights from the train labels. A class absent from the train split gets weight 0:
    it has no sample to weigh, and K counts only the classes present, so the weights average 1 per sample.
    """
    if kind is ClassWeights.NONE:
        return np.ones(num_classes)
    counts = np.bincount(labels, minlength=num_classes).astype(np.float64)
    present = int((counts > 0).sum())
    weights = np.zeros(num_classes)
    np.divide(len(labels), present * counts, out=weights, where=counts > 0)
    return weights


def balanced_accuracy(matrix: IntArray) -> float:
    """Mean recall over the classes that occur (0 for an empty matrix)."""
    support = matrix.sum(axis=1)
    present = support > 0
    if not present.any():
        return 0.0
    return float(np.mean(np.diag(matrix)[present] / support[present]))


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
    return {
        "accuracy": float(tp.sum() / total) if total else 0.0,
        "balanced_accuracy": balanced_accuracy(matrix),
        "macro_f1": float(np.mean(f1)) if f1 else 0.0,
        "precision": precision,
        "recall": recall,
        "support": support.tolist(),
        "confusion_matrix": matrix.tolist(),
        "windows": total,
    }


def majority_class_metrics(
    train_labels: IntArray, true: IntArray, num_classes: int = NUM_CLASSES
) -> dict[str, Any]:
    """The scores of always predicting the train split's most frequent class (the floor to beat)."""
    majority = int(np.bincount(train_labels, minlength=num_classes).argmax())
    predicted = np.full_like(true, majority)
    return classification_metrics(confusion_matrix(true, predicted, num_classes)) | {"class": majority}
