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
    split: Annotated[str, typer.Option(help="train, val or test.")] = "test",
    batch_size: Annotated[int, typer.Option(help="Windows per batch.")] = 64,
    device: Device = DeviceName.AUTO,
    workers: LoaderWorkers = 0,
    as_json: AsJson = False,
) -> None:
    """Accuracy, balanced accuracy, macro F1, per-class precision and recall and the confusion matrix.

    Writes eval-SPLIT.json and confusion-SPLIT.png into the model's run folder; warns when the dataset
    is not the version the classifier was trained on.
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
    typer.echo(
        f"{split}: {report['windows']} windows, accuracy {report['accuracy']:.4f}, "
        f"balanced accuracy {report['balanced_accuracy']:.4f}, macro F1 {report['macro_f1']:.4f}"
    )
    typer.echo(
        f"report: {model / f'eval-{split}.json'}, confusion matrix: {model / f'confusion-{split}.png'}"
    )
