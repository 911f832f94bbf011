"""Scoring a trained run on a dataset split: a classifier, or KARNet as a world model at horizons.

`evaluate_classifier` writes `eval-<split>.json` (scores, the per-window true and predicted classes, and the
majority-class row: always the train split's commonest class) and `confusion-<split>.png` into the
classifier's run folder and returns the same report. It scores best.pt on features computed once per
split from the checkpoint's own frozen network (cached there as features-<split>.pt). It checks the dataset's version id against the one the classifier
was trained on and records a mismatch (the CLI also warns on stderr); it never refuses to score.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from karnet_data.config import canonical_json
from karnet_data.format.dataset import open_dataset
from karnet_data.format.schema import SPLITS, split_name
from karnet_data.stages.actions import class_table
from karnet_models import world_model
from karnet_models.baselines import learning_free_baselines
from karnet_models.classifier import ActionClassifier, ClassifierConfig
from karnet_models.errors import WindowError
from karnet_models.features import SplitFeatures, split_features
from karnet_models.karnet import KARNet, KARNetConfig
from karnet_models.metrics import (
    IntArray,
    classification_metrics,
    confusion_matrix,
    majority_class_metrics,
)
from karnet_models.training.config import BEST_CHECKPOINT, Stage
from karnet_models.training.loop import resolve_device
from karnet_models.training.run_folder import load_checkpoint, load_weights, read_run_config
from karnet_models.training.stages import Runtime
from karnet_models.windows import FrameIndex, WindowDataset

__all__ = ["evaluate_classifier", "predict"]


@torch.no_grad()
def predict(model: ActionClassifier, features: SplitFeatures, *, batch_size: int) -> IntArray:
    """The predicted class of every window of precomputed features, in order."""
    device = next(model.parameters()).device
    model.eval()
    out = [
        model.classify(features.features[i : i + batch_size].to(device)).argmax(dim=1).cpu()
        for i in range(0, len(features.labels), batch_size)
    ]
    return torch.cat(out).numpy().astype(np.int64) if out else np.zeros(0, dtype=np.int64)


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
    split = split_name(split)  # `val`, format 1's name, still accepted
    if split not in SPLITS:
        raise WindowError(f"--split {split!r}: use one of {', '.join(SPLITS)}")
    config = read_run_config(model_dir, expect=Stage.CLASSIFIER, flag="--model")
    dataset = open_dataset(data)
    classifier = config.model_of(ClassifierConfig)
    model = ActionClassifier(classifier)
    load_weights(model, load_checkpoint(model_dir, BEST_CHECKPOINT), model_dir)
    model.to(resolve_device(runtime.device))
    normaliser, window = config.data.normaliser, config.train.window
    index = FrameIndex(dataset, normaliser.state)
    ahead = classifier.label_ahead_s
    features = split_features(
        model.frozen, dataset, split, window=window, normaliser=normaliser, cache_dir=model_dir, index=index,
        label_ahead_s=ahead,
    )  # fmt: skip
    windows = WindowDataset(
        dataset, split, window=window, normaliser=normaliser, images=False, index=index, label_ahead_s=ahead
    )
    if len(features.labels) == 0:
        windows.require(1, "evaluation")
    true = features.labels.numpy().astype(np.int64)
    predicted = predict(model, features, batch_size=batch_size)
    matrix = confusion_matrix(true, predicted, classifier.num_classes)
    train_windows = WindowDataset(
        dataset, "train", window=window, normaliser=normaliser, images=False, index=index, label_ahead_s=ahead
    )
    majority = majority_class_metrics(train_windows.labels(), true, classifier.num_classes)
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
        "state": str(normaliser.state),
        "dataset": {"path": str(data), "version_id": dataset.version_id, "recipe_id": dataset.recipe_id},
        "trained_on": {"version_id": config.data.version_id, "recipe_id": config.data.recipe_id},
        "dataset_version_mismatch": mismatch,
        "warnings": warnings,
        "class_labels": [str(row["label"]) for row in class_table()],
        **classification_metrics(matrix),
        "majority_class": {k: majority[k] for k in ("class", "accuracy", "balanced_accuracy", "macro_f1")},
        "label_ahead_s": ahead,
        "baselines": learning_free_baselines(dataset, windows, true, classifier.num_classes),
        "true": true.tolist(),
        "predicted": predicted.tolist(),
    }
    (model_dir / f"eval-{split}.json").write_text(canonical_json(report))
    from karnet_models.plots import confusion

    title = (
        f"{split}: balanced accuracy {report['balanced_accuracy']:.3f}, macro F1 {report['macro_f1']:.3f}, "
        f"accuracy {report['accuracy']:.3f}"
    )
    confusion(matrix, report["class_labels"], model_dir / f"confusion-{split}.png", title=title)
    return report


def _detail_weights(
    scores: world_model.WindowScores, split: str, scores_on: Callable[[str, bool], world_model.WindowScores]
) -> tuple[float, ...] | None:
    """The detail weights fitted on the validation split (on `split` itself where it is that split);
    None where the validation split has no window long enough (the report then has no "detail")."""
    if split_name(split) == world_model.DETAIL_FIT_SPLIT:
        return scores.detail_weights()
    try:
        return scores_on(world_model.DETAIL_FIT_SPLIT, False).detail_weights()  # the model's series alone
    except WindowError:
        return None


def evaluate_world_model(
    run_dir: Any,
    data: Any,
    *,
    split: str = "test",
    horizons: tuple[int, ...] = world_model.HORIZONS,
    horizons_s: tuple[float, ...] | None = None,
    context: int = world_model.CONTEXT,
    max_windows: int | None = None,
    device: str = "auto",
) -> dict[str, Any]:
    """Score the KARNet of a `karnet train karnet` run at the horizons (frames, or `horizons_s` seconds
    at the dataset's camera rate) on `split`; write RUN/world-model-<split>.json and .png; return it."""
    config = read_run_config(run_dir, expect=Stage.KARNET, flag="--model")
    dataset = open_dataset(data)
    if horizons_s is not None:
        horizons = world_model.to_frames(horizons_s, dataset.info.fps)
    model = KARNet(config.model_of(KARNetConfig))
    load_weights(model, load_checkpoint(run_dir, BEST_CHECKPOINT), run_dir)
    model.to(resolve_device(device))
    normaliser = config.data.normaliser

    def scores_on(on: str, baselines: bool = True) -> world_model.WindowScores:
        return world_model.horizon_scores(
            model, dataset, on, normaliser=normaliser, horizons=horizons, context=context,
            max_windows=max_windows, baselines=baselines,
        )  # fmt: skip

    scores = scores_on(split)
    weights = _detail_weights(scores, split, scores_on)
    report: dict[str, Any] = {
        "model": str(run_dir),
        "split": split,
        "context": context,
        "dataset": {"path": str(data), "version_id": dataset.version_id},
        "trained_on": config.data.version_id,
        "fusion": str(model.config.fusion),
        "state": str(model.config.state),
        "predict": str(model.config.predict),
        **scores.summary(weights),
        "detail_fit_split": world_model.DETAIL_FIT_SPLIT,
    }
    (run_dir / f"world-model-{split}.json").write_text(canonical_json(report))
    world_model.horizon_strip(
        model,
        dataset,
        run_dir / f"world-model-{split}.png",
        split=split,
        normaliser=normaliser,
        horizons=horizons,
        context=context,
    )
    return report
