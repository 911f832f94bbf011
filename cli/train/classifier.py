"""`karnet train classifier`: the action classifier's options, thin over karnet_models.training.registry."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ..common import fails_cleanly
from ..options import (
    BatchSize,
    CheckpointEvery,
    Data,
    Device,
    DeviceName,
    Epochs,
    InputName,
    LoaderWorkers,
    Lr,
    MaxSteps,
    Resume,
    RunOut,
    Seed,
    WeightDecay,
    Window,
    WindowS,
)
from .shared import ClassWeightsName, InitOpt, StateName, given, in_frames, progress, runtime, summary


@fails_cleanly
def train_classifier(
    data: Data,
    out: RunOut,
    karnet: Annotated[
        Path | None,
        typer.Option("--karnet", help="The --out of `karnet train karnet` (not for --input ekf)."),
    ] = None,
    ae: Annotated[
        Path | None,
        typer.Option(
            "--ae", help="For --input latent: the --out of `karnet train ae` (instead of --karnet)."
        ),
    ] = None,
    input: Annotated[
        InputName | None,
        typer.Option(
            "--input",
            # the backslash keeps Rich from reading [predicted next latent, latent] as markup and dropping it
            help="Features: karnet = \\[predicted next latent, latent]; latent = the autoencoder latent alone; "
            "ekf = the window's normalised EKF states alone.",
            show_default="karnet",
        ),
    ] = None,
    state: Annotated[
        StateName | None,
        typer.Option(
            "--state",
            help="EKF state form of --input ekf: paper = world-frame \\[p, v], ego = vehicle-frame. Left out: "
            "paper for ekf; karnet and latent read the state form their KARNet was trained with.",
        ),
    ] = None,
    class_weights: Annotated[
        ClassWeightsName | None,
        typer.Option(
            "--class-weights",
            help="Cross-entropy weights: balanced = N / (K n_c) from the train split (0 for a class it lacks), "
            "none = all 1.",
            show_default="balanced",
        ),
    ] = None,
    label_ahead_s: Annotated[
        float | None,
        typer.Option(
            "--label-ahead-s",
            min=0.0,
            max=10.0,
            help="Predict the action this many seconds after each window's last frame: 0 = the action at "
            "the frame, as in the paper; windows whose label lies past their episode's end are left out.",
            show_default="0",
        ),
    ] = None,
    eval_every: Annotated[
        int | None,
        typer.Option(
            "--eval-every",
            min=1,
            help="Steps between validations.",
            show_default="one at the end of every epoch",
        ),
    ] = None,
    epochs: Epochs = None,
    max_steps: MaxSteps = None,
    batch_size: BatchSize = None,
    lr: Lr = None,
    weight_decay: WeightDecay = None,
    seed: Seed = None,
    window: Window = None,
    window_s: WindowS = None,
    checkpoint_every: CheckpointEvery = None,
    device: Device = DeviceName.AUTO,
    workers: LoaderWorkers = 0,
    resume: Resume = False,
    init: InitOpt = None,
) -> None:
    """Train the 9-class action classifier (MLP 128-128-64-9) on a frozen KARNet.

    It reads \\[predicted next latent, latent] and, where the KARNet fuses the state, the window's states it fused (with a
    second MLP on those states alone, whose logits the first adds to). Its features are computed once per split from the frozen network and cached in --out
    (features-SPLIT.pt), so each step trains only the head; best.pt keeps the best validation balanced
    accuracy.
    """
    from karnet_models.classifier import ClassifierInput
    from karnet_models.metrics import ClassWeights
    from karnet_models.training import registry
    from karnet_models.windows import StateForm

    window = in_frames(data, window, window_s, "--window")
    options = registry.ClassifierOptions(
        train=registry.TrainOptions(
            epochs=epochs, max_steps=max_steps, batch_size=batch_size, lr=lr, seed=seed, window=window,
            checkpoint_every=checkpoint_every, eval_every=eval_every, weight_decay=weight_decay,
        ),
        karnet=karnet, ae=ae, input=given(input, ClassifierInput), state=given(state, StateForm),
        class_weights=given(class_weights, ClassWeights), label_ahead_s=label_ahead_s, init=init,
    )  # fmt: skip
    job = registry.resolve(options, out, resume=resume)
    with progress(f"train classifier ({job.input}, cross-entropy)", out) as report:
        result = job.run(data, out, runtime=runtime(device, workers), resume=resume, on_progress=report)
    summary(result)
