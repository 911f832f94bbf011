"""`karnet train karnet`: KARNet's options, thin over karnet_models.training.registry."""

from __future__ import annotations

import enum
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
    WindowS,
)
from .shared import InitOpt, StateName, given, in_frames, progress, runtime, summary

StateOpt = Annotated[
    StateName | None,
    typer.Option(
        "--state",
        help="EKF state form: paper = world-frame \\[p, v] as in the paper (keep it where fidelity matters); "
        "ego = vehicle-frame \\[speed, a_long, a_lat, yaw rate].",
        show_default="paper",
    ),
]


class PredictName(enum.StrEnum):
    """karnet_models.karnet.Predict."""

    CHANGE = "change"
    ABSOLUTE = "absolute"


@fails_cleanly
def train_karnet(
    data: Data,
    out: RunOut,
    ae: Annotated[
        Path | None,
        typer.Option(
            "--ae",
            help="The --out of `karnet train ae`. With --init: the autoencoder to use (one fine-tuned on"
            " this data, say), the GRU coming from the --init run.",
        ),
    ] = None,
    fusion: Annotated[
        FusionName | None, typer.Option(help="Where the EKF state enters.", show_default="early")
    ] = None,
    state: StateOpt = None,
    predict: Annotated[
        PredictName | None,
        typer.Option(
            "--predict",
            help="change = the next latent as the last one plus a learnt change that starts at zero (it "
            "starts at copying the last frame); absolute = the paper's next latent from the GRU alone.",
            show_default="change",
        ),
    ] = None,
    horizon: Annotated[
        int | None,
        typer.Option(
            "--horizon",
            min=1,
            max=1000,
            help="The last N frames of each --window are predicted open loop, the model's own predictions "
            "fed back (1 = each frame from the true one before it, the paper).",
            show_default="1",
        ),
    ] = None,
    horizon_s: Annotated[
        float | None,
        typer.Option(
            "--horizon-s",
            min=0.01,
            max=60.0,
            help="--horizon in seconds, rounded to whole frames (at least 1) at the dataset's camera rate.",
            show_default=False,
        ),
    ] = None,
    freeze_autoencoder: Annotated[
        bool | None,
        typer.Option(
            "--freeze-autoencoder/--train-autoencoder",
            help="Train the GRU alone on the pre-trained autoencoder, or the autoencoder along with it ",
            show_default="train-autoencoder",
        ),
    ] = None,
    reconstruction_weight: Annotated[
        float | None,
        typer.Option(
            "--reconstruction-weight",
            min=0.0,
            max=100.0,
            help="Weight of the frames' own reconstruction in the loss while the autoencoder trains along ",
            show_default="1 for a fresh run, 0 when frozen",
        ),
    ] = None,
    latent_loss: Annotated[
        bool | None,
        typer.Option(
            "--latent-loss/--pixel-loss",
            help="With --freeze-autoencoder: the loss on latents (MSE to the encoder's latent of each true "
            "frame, 2.5-3x cheaper a step on a CPU) instead of on decoded frames (--loss).",
            show_default="pixel-loss",
        ),
    ] = None,
    relative_loss: Annotated[
        bool | None,
        typer.Option(
            "--relative-loss/--plain-loss",
            help="With --latent-loss: each predicted frame's MSE divided by copying the last latent's, so "
            "that every horizon weighs alike (plain MSE lets the far frames drown the next one).",
            show_default="plain-loss",
        ),
    ] = None,
    epochs: Epochs = None,
    max_steps: MaxSteps = None,
    batch_size: BatchSize = None,
    lr: Lr = None,
    seed: Seed = None,
    loss: LossOpt = None,
    window: KarnetWindow = None,
    window_s: WindowS = None,
    checkpoint_every: CheckpointEvery = None,
    device: Device = DeviceName.AUTO,
    workers: LoaderWorkers = 0,
    resume: Resume = False,
    init: InitOpt = None,
) -> None:
    """Train KARNet: the GRU on the pre-trained autoencoder (trained along, or frozen), on windows of T
    frames whose last --horizon frames it predicts open loop."""
    from karnet_models.karnet import Fusion, Predict
    from karnet_models.losses import Loss
    from karnet_models.training import registry
    from karnet_models.windows import StateForm

    window = in_frames(data, window, window_s, "--window", least=2)
    horizon = in_frames(data, horizon, horizon_s, "--horizon")
    options = registry.KARNetOptions(
        train=registry.TrainOptions(
            epochs=epochs, max_steps=max_steps, batch_size=batch_size, lr=lr, seed=seed,
            loss=given(loss, Loss), window=window, checkpoint_every=checkpoint_every, horizon=horizon,
            freeze_autoencoder=freeze_autoencoder, reconstruction_weight=reconstruction_weight,
            latent_loss=latent_loss, relative_loss=relative_loss,
        ),
        ae=ae, fusion=given(fusion, Fusion), state=given(state, StateForm), predict=given(predict, Predict),
        init=init,
    )  # fmt: skip
    job = registry.resolve(options, out, resume=resume)
    loss_name = (
        "MSE on latents over the latent copy's"
        if job.train.relative_loss
        else "MSE on latents"
        if job.train.latent_loss
        else str(job.train.loss).replace("msssim", "MS-SSIM").upper()
    )
    with progress(f"train karnet ({job.fusion}, {job.state} state, {loss_name})", out) as report:
        result = job.run(data, out, runtime=runtime(device, workers), resume=resume, on_progress=report)
    summary(result)
