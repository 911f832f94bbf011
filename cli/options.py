"""Options and arguments shared by the commands, as `Annotated` aliases, and the closed sets as Enums.

The defaults here are literals on purpose: the libraries' config modules import pyarrow or torch, and
`karnet --help` must stay instant. tests/cli/test_help_defaults.py compares every default a command
shows (its `[default: ...]` or a "(default ...)" in its help) with the config dataclass it comes from,
so a literal cannot drift from the code.

The Enums mirror `karnet_models` ones (`Fusion`, `ClassifierInput`, `Loss`) for the same reason; the
same test checks that they hold the same values.
"""

from __future__ import annotations

import enum
import re
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, TypeVar, cast

import typer

E = TypeVar("E", bound=enum.Enum)


def choice(enum_type: type[E], flag: str) -> Callable[[str], E]:
    """A parser for an Enum option whose refusal names every choice: `--view must be heading-up or world`."""
    values = [str(member.value) for member in enum_type]
    allowed = " or ".join([", ".join(values[:-1]), values[-1]] if len(values) > 1 else values)

    def parse(value: str) -> E:
        try:
            return enum_type(value)
        except ValueError:
            raise typer.BadParameter(f"{flag} must be {allowed}, not {value!r}") from None

    return parse


def metavar(enum_type: type[enum.Enum]) -> str:
    return "<" + "|".join(str(member.value) for member in enum_type) + ">"


# --- closed sets -------------------------------------------------------------------------------------


class View(enum.StrEnum):
    """HighwayConfig.view, spelt for the command line."""

    HEADING_UP = "heading-up"
    WORLD = "world"


class Camera(enum.StrEnum):
    """The Udacity cameras (UdacitySource's `camera`)."""

    CENTER = "center"
    LEFT = "left"
    RIGHT = "right"


class Attitude(enum.StrEnum):
    """EkfConfig.attitude, spelt for the command line."""

    GYRO = "gyro"
    IMU_ORIENTATION = "imu-orientation"


class DeviceName(enum.StrEnum):
    """Runtime.device."""

    AUTO = "auto"
    CPU = "cpu"
    CUDA = "cuda"


class LossName(enum.StrEnum):
    """karnet_models.losses.Loss."""

    MSSSIM = "msssim"
    MSE = "mse"


class FusionName(enum.StrEnum):
    """karnet_models.karnet.Fusion."""

    NONE = "none"
    EARLY = "early"
    LATE = "late"


class InputName(enum.StrEnum):
    """karnet_models.classifier.ClassifierInput."""

    KARNET = "karnet"
    LATENT = "latent"
    EKF = "ekf"


# --- datasets and their builds -----------------------------------------------------------------------

# A dataset is a folder or a URL of pyarrow's file systems (`s3://bucket/prefix`); kept as text, since a
# Path turns `s3://b/x` into `s3:/b/x`. The endpoint of an S3-compatible store: AWS_ENDPOINT_URL.
URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")  # karnet_data.format.store.URL, without importing pyarrow


def location(text: str) -> Path | str:
    """A dataset argument as the libraries take it: a local path as a Path, a URL kept whole."""
    return text if URL.match(text) else Path(text)


def is_remote(text: str) -> bool:
    return URL.match(text) is not None and not text.lower().startswith("file://")


def dataset_location(text: str) -> Path:
    """A `--data` value: `location`, typed Path because the training entry points still annotate
    `data: Path`; each only hands it to `open_dataset`, which takes a folder or a URL (widen those to
    `Path | str` to drop this cast)."""
    return cast(Path, location(text))


DatasetDir = Annotated[
    str,
    typer.Argument(
        help="A dataset written by `karnet ingest`: a folder, or a URL such as s3://bucket/prefix."
    ),
]
DatasetOut = Annotated[
    str,
    typer.Option(
        "--out",
        "-o",
        help="Dataset to create: a folder, or a URL such as s3://bucket/prefix (built locally, then "
        "uploaded with its manifest last); refused if it exists, see --overwrite.",
    ),
]
BuildWorkers = Annotated[
    int, typer.Option("--workers", "-j", min=1, help="Drives processed in parallel; output is identical.")
]
BuildThreads = Annotated[
    int | None,
    typer.Option(
        "--threads",
        min=1,
        help="Threads per worker for the frame work (decode, square, encode); output is identical "
        "(default the cores available to the process divided among --workers).",
    ),
]
Overwrite = Annotated[
    bool,
    typer.Option(
        "--overwrite", help="Replace an existing dataset at --out (only once the new one is complete)."
    ),
]
Mcap = Annotated[
    bool,
    typer.Option("--mcap", help="Also write mcap/EPISODE.mcap for Foxglove (not part of the version id)."),
]
UseRay = Annotated[
    bool,
    typer.Option(
        "--ray",
        help='Run the drives as Ray tasks (pip install -e ".\\[ray]") on the cluster of --ray-address or '
        "RAY_ADDRESS, else on a local Ray instance of --workers CPUs (all cores at --workers 1); each "
        "task takes --threads CPUs, 1 unless given. Output is identical.",
    ),
]
RayAddress = Annotated[
    str | None,
    typer.Option(
        "--ray-address",
        metavar="HOST:PORT",
        help="Ray cluster to run on (HOST:PORT, or ray://HOST:PORT for Ray Client); implies --ray. "
        "Every node needs karnet and the bags at the same path.",
    ),
]
AsJson = Annotated[bool, typer.Option("--json", help="Print one JSON object.")]

# --- ROS bags ----------------------------------------------------------------------------------------

BagPaths = Annotated[
    list[Path], typer.Argument(help="ROS1 .bag files, ROS2 bag folders, .mcap files, or folders of them.")
]
JoinGap = Annotated[
    float, typer.Option("--join-gap-s", min=0.0, help="Pause (s) that separates two drives in a folder.")
]
AttitudeOpt = Annotated[
    Attitude,
    typer.Option(
        "--attitude",
        parser=choice(Attitude, "--attitude"),
        metavar=metavar(Attitude),
        help="EKF attitude: gyro (integrate the angular rate) or imu-orientation (the IMU message's "
        "quaternion, for IMUs whose gyro reads zero, like the Udacity CH03 drives').",
    ),
]

# --- training and evaluation -------------------------------------------------------------------------
# Tunable options default to None so that `--resume` can take them from the run folder (see train/);
# the help names the default of a fresh run.

Data = Annotated[
    Path,
    typer.Option(
        "--data",
        parser=dataset_location,
        metavar="PATH|URL",
        help="Dataset written by `karnet ingest`: a folder, or a URL such as s3://bucket/prefix.",
    ),
]
RunOut = Annotated[Path, typer.Option("--out", help="Run folder to create (or to continue with --resume).")]
Epochs = Annotated[int | None, typer.Option(help="Epochs to train (default 10, or none with --max-steps).")]
MaxSteps = Annotated[int | None, typer.Option(help="Stop after this many optimiser steps.")]
BatchSize = Annotated[int | None, typer.Option(help="Windows per batch (default 64).")]
Lr = Annotated[float | None, typer.Option(help="Adam learning rate, decayed by a cosine (default 1e-3).")]
Seed = Annotated[int | None, typer.Option(help="Seed of the weights and the batch order (default 0).")]
LossOpt = Annotated[LossName | None, typer.Option("--loss", help="Reconstruction loss (default msssim).")]
Window = Annotated[int | None, typer.Option(help="Frames per window, T (default 4).")]
CheckpointEvery = Annotated[int | None, typer.Option(help="Steps between last.pt saves (default 500).")]
Device = Annotated[DeviceName, typer.Option(help="Where to run the model.")]
LoaderWorkers = Annotated[int, typer.Option(help="Data-loader processes that read and decode frames.")]
Resume = Annotated[bool, typer.Option("--resume", help="Continue the run in --out from its last.pt.")]
