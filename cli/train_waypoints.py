"""`karnet train waypoints`: thin over karnet_models.training.waypoints (registered on `train` by app.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import fails_cleanly
from .options import (
    BatchSize,
    CheckpointEvery,
    Data,
    Device,
    DeviceName,
    Epochs,
    Lr,
    MaxSteps,
    Resume,
    RunOut,
    Seed,
    Window,
)
from .train import _progress, _summary, recorded, train_config


@fails_cleanly
def train_waypoints(
    data: Data,
    out: RunOut,
    karnet: Annotated[
        Path | None, typer.Option("--karnet", help="The --out of `karnet train karnet` (frozen).")
    ] = None,
    epochs: Epochs = None,
    max_steps: MaxSteps = None,
    batch_size: BatchSize = None,
    lr: Lr = None,
    seed: Seed = None,
    window: Window = None,
    checkpoint_every: CheckpointEvery = None,
    device: Device = DeviceName.AUTO,
    resume: Resume = False,
) -> None:
    """Train the waypoint network (four command branches, GRU of 64) on a frozen KARNet.

    Its features \\[predicted next latent, latent] are computed once per split and cached in --out; the
    loss is L1 on the two waypoints (m, the car's frame) plus L1 on the speed ahead (m/s); waypoints.png
    draws predicted against true waypoints of validation windows.
    """
    from karnet_models.training.config import Stage
    from karnet_models.training.waypoints import train_waypoints as train

    run = recorded(out, Stage.WAYPOINTS, resume)
    config = train_config(
        run, epochs=epochs, max_steps=max_steps, batch_size=batch_size, lr=lr, seed=seed, window=window,
        checkpoint_every=checkpoint_every,
    )  # fmt: skip
    with _progress("train waypoints") as report:
        result = train(
            data, out, karnet=karnet, train=config, device=device.value, resume=resume, on_progress=report
        )
    _summary(result)
