"""`karnet train waypoints`: the waypoint network's options, thin over karnet_models.training.registry."""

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
    Lr,
    MaxSteps,
    Resume,
    RunOut,
    Seed,
    Window,
)
from .shared import InitOpt, StateName, given, progress, runtime, summary


@fails_cleanly
def train_waypoints(
    data: Data,
    out: RunOut,
    karnet: Annotated[
        Path | None, typer.Option("--karnet", help="The --out of `karnet train karnet` (frozen).")
    ] = None,
    state: Annotated[
        StateName | None,
        typer.Option(
            "--state",
            help="Without --karnet: train on the window's EKF states alone, in this form (paper = world-frame "
            "\\[p, v], ego = vehicle-frame): the baseline that says what the images add. With --karnet the "
            "state form is the KARNet's.",
        ),
    ] = None,
    states: Annotated[
        Path | None,
        typer.Option(
            "--states",
            metavar="RUN",
            help="With a --karnet that fuses the state: the --out of a states-alone run (`train waypoints "
            "--state`, the same data and window); the head gets a branch on the states that starts as "
            "that network, and the images add to it.",
        ),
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
    init: InitOpt = None,
) -> None:
    """Train the waypoint network (four command branches, GRU of 64) on a frozen KARNet (or, with
    --state and no --karnet, on the EKF states alone).

    Its features \\[predicted next latent, latent] are computed once per split and cached in --out; the
    loss is L1 on the two waypoints (m, the car's frame) plus L1 on the speed ahead (m/s); waypoints.png
    draws predicted against true waypoints of validation windows.
    """
    from karnet_models.training import registry
    from karnet_models.windows import StateForm

    if karnet is not None and state is not None:
        raise typer.BadParameter("--state is for the states-alone baseline: leave it out with --karnet")
    if states is not None and karnet is None:
        raise typer.BadParameter("--states gives a fused head its state branch: pass the --karnet too")

    options = registry.WaypointOptions(
        train=registry.TrainOptions(
            epochs=epochs, max_steps=max_steps, batch_size=batch_size, lr=lr, seed=seed, window=window,
            checkpoint_every=checkpoint_every,
        ),
        karnet=karnet, state=given(state, StateForm), init=init, states=states,
    )  # fmt: skip
    job = registry.resolve(options, out, resume=resume)
    with progress("train waypoints (L1)", out) as report:
        result = job.run(data, out, runtime=runtime(device), resume=resume, on_progress=report)
    summary(result)
