"""`karnet train ae`: the autoencoder's options, thin over karnet_models.training.registry."""

from __future__ import annotations

from typing import Annotated

import typer

from ..common import fails_cleanly
from ..options import (
    CheckpointEvery,
    Data,
    Device,
    DeviceName,
    Epochs,
    FrameBatchSize,
    LoaderWorkers,
    LossOpt,
    Lr,
    MaxSteps,
    Resume,
    RunOut,
    Seed,
    int_list,
    power_of_two,
)
from .shared import InitOpt, LatentName, given, progress, runtime, summary

ImageSizeOpt = Annotated[
    int | None,
    typer.Option(
        "--image-size",
        callback=power_of_two(8),  # the encoder halves the side down to 4x4
        help="Frame side: 256, 128 or 64, resized at load; the encoder's depth follows.",
        show_default="256",
    ),
]
WidthsOpt = Annotated[
    str | None,
    typer.Option(
        "--widths",
        callback=int_list,
        metavar="W,W,...",
        help="Encoder widths, one per halving down to 4x4, e.g. 16,32,64,64 at 64 px.",
        show_default="the paper's 2,4,8,16,32,64, its last ones at smaller sizes",
    ),
]
LatentOpt = Annotated[
    LatentName | None,
    typer.Option(
        "--latent",
        help="vector = the paper's 128x1x1; spatial = the 4x4 map squeezed to 8x4x4.",
        show_default="vector",
    ),
]
MeanOffsetOpt = Annotated[
    bool | None,
    typer.Option(
        "--mean-offset/--no-mean-offset",
        help="Decoder output = sigmoid(out + logit(mean training frame)), so it starts at the mean frame.",
        show_default="mean-offset",
    ),
]


def parse_widths(text: str | None) -> tuple[int, ...] | None:
    from karnet_data.errors import ConfigError

    if text is None:
        return None
    try:
        return tuple(int(w) for w in text.split(","))
    except ValueError:
        raise ConfigError(f"--widths {text!r}: give integers separated by commas, e.g. 16,32,64,64") from None


@fails_cleanly
def train_ae(
    data: Data,
    out: RunOut,
    epochs: Epochs = None,
    max_steps: MaxSteps = None,
    batch_size: FrameBatchSize = None,
    lr: Lr = None,
    seed: Seed = None,
    loss: LossOpt = None,
    image_size: ImageSizeOpt = None,
    widths: WidthsOpt = None,
    latent: LatentOpt = None,
    mean_offset: MeanOffsetOpt = None,
    checkpoint_every: CheckpointEvery = None,
    device: Device = DeviceName.AUTO,
    workers: LoaderWorkers = 0,
    resume: Resume = False,
    init: InitOpt = None,
) -> None:
    """Pre-train the autoencoder (1x256x256 <-> 128, or smaller frames) on single frames of the train split.

    MS-SSIM uses as many scales as the frame size allows: 5 at 256 px, 4 at 128, 3 at 64.
    """
    from karnet_models.autoencoder import Latent
    from karnet_models.losses import Loss, msssim_scales
    from karnet_models.training import registry

    options = registry.AutoencoderOptions(
        train=registry.TrainOptions(
            epochs=epochs, max_steps=max_steps, batch_size=batch_size, lr=lr, seed=seed,
            loss=given(loss, Loss), checkpoint_every=checkpoint_every,
        ),
        image_size=image_size, widths=parse_widths(widths), latent=given(latent, Latent),
        mean_offset=mean_offset, init=init,
    )  # fmt: skip
    job = registry.resolve(options, out, resume=resume)
    side = job.model.image_size
    measure = (
        f"MS-SSIM {msssim_scales(side)} scales"
        if job.train.loss is Loss.MSSSIM
        else str(job.train.loss).upper()
    )
    with progress(f"train ae ({side} px, {measure})", out) as report:
        result = job.run(data, out, runtime=runtime(device, workers), resume=resume, on_progress=report)
    summary(result)
