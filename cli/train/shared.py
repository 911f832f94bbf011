"""What the train commands share: the mirrored enums, the progress bar, the summary line, the runtime.

Nothing here imports torch or the libraries at import time, so `karnet --help` stays instant.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, TypeVar

import typer

from ..common import progress_bar, status, stop_note
from ..options import DeviceName

if TYPE_CHECKING:
    from karnet_models.training.loop import FitResult, Progress
    from karnet_models.training.stages import Runtime

E = TypeVar("E", bound=enum.Enum)

InitOpt = Annotated[
    Path | None,
    typer.Option(
        "--init",
        help="Fine-tune: start from the weights (best.pt) of this run of the same stage; the model options "
        "left out are its own, those given must agree. A --resume continues from its own last.pt.",
    ),
]


class StateName(enum.StrEnum):
    """karnet_models.windows.StateForm."""

    PAPER = "paper"
    EGO = "ego"


class ClassWeightsName(enum.StrEnum):
    """karnet_models.metrics.ClassWeights."""

    BALANCED = "balanced"
    NONE = "none"


class LatentName(enum.StrEnum):
    """karnet_models.autoencoder.Latent."""

    VECTOR = "vector"
    SPATIAL = "spatial"


def given(value: enum.Enum | None, kind: type[E]) -> E | None:
    """A command-line enum as the library's (None: the option was left out)."""
    return None if value is None else kind(value.value)


def in_frames(
    data: str | Path, frames: int | None, seconds: float | None, flag: str, least: int = 1
) -> int | None:
    """A span given in frames (`--window`), or in seconds (`--window-s`) made whole frames at the camera
    rate of the dataset `data`; a usage error when both are given."""
    if seconds is None:
        return frames
    if frames is not None:
        raise typer.BadParameter(f"give {flag} or {flag}-s, not both")
    from karnet_data.format.dataset import open_dataset
    from karnet_models.windows import span_frames

    fps = open_dataset(data).info.fps
    if not fps > 0:
        raise typer.BadParameter(f"{data}: meta/info.json gives no camera rate; give {flag} in frames")
    return span_frames(seconds, fps, least)


def runtime(device: DeviceName, workers: int = 0) -> Runtime:
    from karnet_models.training.stages import Runtime

    return Runtime(device=device.value, workers=workers)


@contextmanager
def progress(description: str, out: Path | None = None) -> Iterator[Callable[[Progress], None]]:
    """A progress callback that opens the bar at the first step (when the total is known), with a status
    line before it (the dataset opened, windows indexed, features computed) and after it (checkpoints and
    pictures written), so a run is never silent; a stop meanwhile says what the run folder `out` kept and
    how to go on (`resume_note`)."""
    with ExitStack() as stack:
        if out is not None:
            stack.enter_context(stop_note(resume_note(out)))
        waiting, bar = stack.enter_context(ExitStack()), stack.enter_context(ExitStack())
        waiting.enter_context(status(f"{description}: opening the dataset and indexing its windows"))
        advance: Callable[[int, str], None] | None = None
        done = 0

        def report(event: Progress) -> None:
            nonlocal advance, done
            if advance is None:
                waiting.close()
                advance = bar.enter_context(progress_bar(description, event.total))
            advance(event.step - done, f"epoch {event.epoch}  loss {event.loss:.4f}")
            done = event.step
            if done >= event.total:  # the bar is full: the loop goes on to its last validation and pictures
                bar.close()
                waiting.enter_context(status(f"{description}: validating, writing best.pt and pictures"))

        yield report


def resume_note(out: Path) -> Callable[[], str]:
    """What a stopped training run kept: its last checkpoint to --resume from, or nothing yet."""

    def note() -> str:
        if (out / "last.pt").is_file():
            return f"{out} keeps its last checkpoint (last.pt): continue with the same command and --resume"
        if (out / "config.json").is_file():
            return f"{out} holds no checkpoint yet: the same command with --resume starts it again"
        return f"nothing was kept in {out}: run the same command again"

    return note


def summary(result: FitResult) -> None:
    """The run's scores in one line, then each warning on what they are worth (the loop logged them at the
    start too, long before a user reads the scores)."""
    from karnet_models.training.distributed import is_main

    if not is_main():  # under torchrun: one summary, from rank 0
        return
    best = "" if result.best_score is None else f", best val balanced accuracy {result.best_score:.4f}"
    if result.already_finished:
        typer.echo(
            f"{result.run_dir}: already finished ({result.steps} steps, {result.epochs} epochs), nothing "
            f"trained; its final loss {result.final_loss:.4f}, best {result.best_loss:.4f}{best}"
        )
    else:
        typer.echo(
            f"{result.run_dir}: {result.steps} steps, {result.epochs} epochs, "
            f"final loss {result.final_loss:.4f}, best {result.best_loss:.4f}{best}"
        )
    for line in result.warnings:
        typer.echo(f"warning: {line}", err=True)
