"""`karnet train karnet`: KARNet's options, thin over karnet_models.training.registry."""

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
    FusionName,
    KarnetWindow,
    LoaderWorkers,
    LossOpt,
    Lr,
    MaxSteps,
    Resume,
    RunOut,
    Seed,
)
from .shared import StateName, given, progress, runtime, summary

StateOpt = Annotated[
    StateName | None,
    typer.Option(
        "--state",
        help="EKF state form: paper = world-frame \\[p, v] as in the paper (keep it where fidelity matters); "
        "ego = vehicle-frame \\[speed, a_long, a_lat, yaw rate] (default paper).",
    ),
]


@fails_cleanly
def train_karnet(
    data: Data,
    out: RunOut,
    ae: Annotated[Path | None, typer.Option("--ae", help="The --out of `karnet train ae`.")] = None,
    fusion: Annotated[
        FusionName | None, typer.Option(help="Where the EKF state enters (default early).")
    ] = None,
    state: StateOpt = None,
    epochs: Epochs = None,
    max_steps: MaxSteps = None,
    batch_size: BatchSize = None,
    lr: Lr = None,
    seed: Seed = None,
    loss: LossOpt = None,
    window: KarnetWindow = None,
    checkpoint_every: CheckpointEvery = None,
    device: Device = DeviceName.AUTO,
    workers: LoaderWorkers = 0,
    resume: Resume = False,
) -> None:
    """Train KARNet: the pre-trained autoencoder (not frozen) and the GRU, on windows of T frames."""
    from karnet_models.karnet import Fusion
    from karnet_models.losses import Loss
    from karnet_models.training import registry
    from karnet_models.windows import StateForm

    options = registry.KARNetOptions(
        train=registry.TrainOptions(
            epochs=epochs, max_steps=max_steps, batch_size=batch_size, lr=lr, seed=seed,
            loss=given(loss, Loss), window=window, checkpoint_every=checkpoint_every,
        ),
        ae=ae, fusion=given(fusion, Fusion), state=given(state, StateForm),
    )  # fmt: skip
    job = registry.resolve(options, out, resume=resume)
    with progress(f"train karnet ({job.fusion}, {job.state} state)", out) as report:
        result = job.run(data, out, runtime=runtime(device, workers), resume=resume, on_progress=report)
    summary(result)
