"""`karnet train ae | karnet | classifier`: thin over karnet_models.training.stages.

torch is imported inside the commands, so `karnet --help` stays instant. Tunable options default to
None: a fresh run fills them from the paper's defaults, and `--resume` takes them from the run folder,
so only an option given on the command line can disagree with the run being resumed.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from .common import fails_cleanly, progress_bar
from .options import (
    BatchSize,
    CheckpointEvery,
    Data,
    Device,
    DeviceName,
    Epochs,
    FusionName,
    InputName,
    LoaderWorkers,
    LossOpt,
    Lr,
    MaxSteps,
    Resume,
    RunOut,
    Seed,
    Window,
)

if TYPE_CHECKING:
    from karnet_models.training.config import RunConfig, Stage, TrainConfig
    from karnet_models.training.loop import FitResult, Progress

app = typer.Typer(
    help="Train the autoencoder, then KARNet from it, then the action classifier on a frozen KARNet.",
    no_args_is_help=True,
)


def recorded(out: Path, stage: Stage, resume: bool) -> RunConfig | None:
    """With --resume, the config of the run in --out (None for a fresh run)."""
    from karnet_models.training.config import CONFIG_FILE
    from karnet_models.training.run_folder import read_run_config

    if resume and (out / CONFIG_FILE).is_file():
        return read_run_config(out, expect=stage, flag="--out")
    return None


def train_config(run: RunConfig | None, **given: Any) -> TrainConfig:
    """Defaults (or the resumed run's recorded config) with the options that were given."""
    from karnet_models.losses import Loss
    from karnet_models.training.config import TrainConfig

    options = {k: (v.value if isinstance(v, enum.Enum) else v) for k, v in given.items() if v is not None}
    if "loss" in options:
        options["loss"] = Loss(options["loss"])
    if "max_steps" in options and "epochs" not in options and run is None:
        options["epochs"] = None  # --max-steps alone: as many epochs as those steps take
    return dataclasses.replace(run.train if run is not None else TrainConfig(), **options)


@contextmanager
def _progress(description: str) -> Iterator[Callable[[Progress], None]]:
    """A progress callback that opens the bar at the first step (when the total is known)."""
    with ExitStack() as stack:
        advance: Callable[[int, str], None] | None = None
        done = 0

        def report(event: Progress) -> None:
            nonlocal advance, done
            if advance is None:
                advance = stack.enter_context(progress_bar(description, event.total))
            advance(event.step - done, f"epoch {event.epoch}  loss {event.loss:.4f}")
            done = event.step

        yield report


def _summary(result: FitResult) -> None:
    typer.echo(
        f"{result.run_dir}: {result.steps} steps, {result.epochs} epochs, "
        f"final loss {result.final_loss:.4f}, best {result.best_loss:.4f}"
    )


def _runtime(device: DeviceName, workers: int) -> Any:
    from karnet_models.training.stages import Runtime

    return Runtime(device=device.value, workers=workers)


@app.command("ae")
@fails_cleanly
def train_ae(
    data: Data,
    out: RunOut,
    epochs: Epochs = None,
    max_steps: MaxSteps = None,
    batch_size: BatchSize = None,
    lr: Lr = None,
    seed: Seed = None,
    loss: LossOpt = None,
    checkpoint_every: CheckpointEvery = None,
    device: Device = DeviceName.AUTO,
    workers: LoaderWorkers = 0,
    resume: Resume = False,
) -> None:
    """Pre-train the autoencoder (1x256x256 <-> 128) on single frames of the train split."""
    from karnet_models.training.config import Stage
    from karnet_models.training.stages import train_autoencoder

    config = train_config(
        recorded(out, Stage.AE, resume), epochs=epochs, max_steps=max_steps, batch_size=batch_size, lr=lr, seed=seed,
        loss=loss, checkpoint_every=checkpoint_every,
    )  # fmt: skip
    with _progress("train ae") as report:
        result = train_autoencoder(
            data, out, train=config, runtime=_runtime(device, workers), resume=resume, on_progress=report
        )
    _summary(result)


@app.command("karnet")
@fails_cleanly
def train_karnet(
    data: Data,
    out: RunOut,
    ae: Annotated[Path | None, typer.Option("--ae", help="The --out of `karnet train ae`.")] = None,
    fusion: Annotated[
        FusionName | None, typer.Option(help="Where the EKF state enters (default early).")
    ] = None,
    epochs: Epochs = None,
    max_steps: MaxSteps = None,
    batch_size: BatchSize = None,
    lr: Lr = None,
    seed: Seed = None,
    loss: LossOpt = None,
    window: Window = None,
    checkpoint_every: CheckpointEvery = None,
    device: Device = DeviceName.AUTO,
    workers: LoaderWorkers = 0,
    resume: Resume = False,
) -> None:
    """Train KARNet: the pre-trained autoencoder (not frozen) and the GRU, on windows of T frames."""
    from karnet_models.karnet import Fusion
    from karnet_models.training import stages
    from karnet_models.training.config import Stage

    run = recorded(out, Stage.KARNET, resume)
    config = train_config(
        run, epochs=epochs, max_steps=max_steps, batch_size=batch_size, lr=lr, seed=seed, loss=loss,
        window=window, checkpoint_every=checkpoint_every,
    )  # fmt: skip
    if fusion is not None:
        chosen = Fusion(fusion.value)
    else:
        chosen = run.karnet.fusion if run is not None and run.karnet is not None else Fusion.EARLY
    with _progress(f"train karnet ({chosen})") as report:
        result = stages.train_karnet(
            data, out, ae=ae, fusion=chosen, train=config, runtime=_runtime(device, workers), resume=resume,
            on_progress=report,
        )  # fmt: skip
    _summary(result)


@app.command("classifier")
@fails_cleanly
def train_classifier(
    data: Data,
    out: RunOut,
    karnet: Annotated[
        Path | None,
        typer.Option("--karnet", help="The --out of `karnet train karnet` (not for --input ekf)."),
    ] = None,
    input: Annotated[
        InputName | None,
        typer.Option(
            "--input",
            # the backslash keeps Rich from reading [predicted next latent, latent] as markup and dropping it
            help="Features: karnet = \\[predicted next latent, latent]; latent = the autoencoder latent alone; "
            "ekf = the window's normalised EKF states alone (default karnet).",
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
    workers: LoaderWorkers = 0,
    resume: Resume = False,
) -> None:
    """Train the 9-class action classifier (MLP 256-128-128-64-9) on a frozen KARNet."""
    from karnet_models.classifier import ClassifierInput
    from karnet_models.training import stages
    from karnet_models.training.config import Stage

    run = recorded(out, Stage.CLASSIFIER, resume)
    config = train_config(
        run, epochs=epochs, max_steps=max_steps, batch_size=batch_size, lr=lr, seed=seed, window=window,
        checkpoint_every=checkpoint_every,
    )  # fmt: skip
    if input is not None:
        chosen = ClassifierInput(input.value)
    else:
        chosen = (
            run.classifier.input if run is not None and run.classifier is not None else ClassifierInput.KARNET
        )
    with _progress(f"train classifier ({chosen})") as report:
        result = stages.train_classifier(
            data, out, karnet=karnet, input=chosen, train=config, runtime=_runtime(device, workers),
            resume=resume, on_progress=report,
        )  # fmt: skip
    _summary(result)
