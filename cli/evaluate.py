"""`karnet eval-classifier`: score a trained classifier on a dataset split (torch imported lazily)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from .common import fails_cleanly
from .options import AsJson, Data, Device, DeviceName, LoaderWorkers


@fails_cleanly
def eval_classifier(
    data: Data,
    model: Annotated[Path, typer.Option("--model", help="The --out of `karnet train classifier`.")],
    split: Annotated[
        str, typer.Option(metavar="<train|validation|test>", help="The split to score (val: validation).")
    ] = "test",
    batch_size: Annotated[int, typer.Option(min=1, help="Windows per batch.")] = 64,
    device: Device = DeviceName.AUTO,
    workers: LoaderWorkers = 0,
    as_json: AsJson = False,
) -> None:
    """Balanced accuracy, macro F1, accuracy, per-class precision and recall and the confusion matrix,
    beside the majority class of the train split.

    Writes eval-SPLIT.json (with each window's true and predicted class) and confusion-SPLIT.png into the
    model's run folder; warns when the dataset is not the version the classifier was trained on.
    """
    from karnet_models.evaluate import evaluate_classifier
    from karnet_models.training.stages import Runtime

    report = evaluate_classifier(
        model, data, split=split, batch_size=batch_size, runtime=Runtime(device=device.value, workers=workers)
    )
    for warning in report["warnings"]:
        typer.echo(f"warning: {warning}", err=True)
    if as_json:
        typer.echo(json.dumps(report, sort_keys=True))
        return
    majority = report["majority_class"]
    typer.echo(
        f"{split}: {report['windows']} windows, balanced accuracy {report['balanced_accuracy']:.4f}, "
        f"macro F1 {report['macro_f1']:.4f}, accuracy {report['accuracy']:.4f}"
    )
    typer.echo(
        f"majority class ({majority['class']}): balanced accuracy {majority['balanced_accuracy']:.4f}, "
        f"macro F1 {majority['macro_f1']:.4f}, accuracy {majority['accuracy']:.4f}"
    )
    typer.echo(
        f"report: {model / f'eval-{split}.json'}, confusion matrix: {model / f'confusion-{split}.png'}"
    )
