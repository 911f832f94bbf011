"""Options and arguments shared by the commands, as `Annotated` aliases, and the closed sets as Enums.

The defaults here are literals on purpose: the libraries' config modules import pyarrow or torch, and
`karnet --help` must stay instant. tests/cli/test_help_defaults.py compares every default a command
shows (its `[default: ...]`: the option's default, or its `show_default` words where it defaults to None)
with the config dataclass it comes from, so a literal cannot drift from the code.

The Enums mirror `karnet_models` ones (`Fusion`, `ClassifierInput`, `Loss`) for the same reason; the
same test checks that they hold the same values.
"""

from __future__ import annotations

import enum
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar, cast

import typer

E = TypeVar("E", bound=enum.Enum)
MAX_SEED = 2**32 - 1  # every seed consumer (numpy, torch, highway-env) takes a 32-bit seed


# --- ranges: every numeric option is checked where it is parsed, a bad value a usage error (exit 2) ---
# Integers use Typer's min/max; floats also need these callbacks, since nan and inf pass a bare bound.


def _flag(param: typer.CallbackParam) -> str:
    return max(param.opts, key=len)


def finite(
    *, above: float | None = None, at_least: float | None = None
) -> Callable[[typer.Context, typer.CallbackParam, float | None], float | None]:
    """A callback refusing nan, inf and values not `above` (or not `at_least`) a bound, naming the flag."""

    def check(ctx: typer.Context, param: typer.CallbackParam, value: float | None) -> float | None:
        if value is None:
            return None
        low_ok = (above is None or value > above) and (at_least is None or value >= at_least)
        if not (math.isfinite(value) and low_ok):
            bound = (
                f" > {above:g}" if above is not None else f" >= {at_least:g}" if at_least is not None else ""
            )
            raise typer.BadParameter(f"{_flag(param)} must be a finite number{bound}, got {value}")
        return value

    return check


def power_of_two(
    minimum: int,
) -> Callable[[typer.Context, typer.CallbackParam, int | None], int | None]:
    """A callback refusing an integer that is not a power of two of at least `minimum`."""

    def check(ctx: typer.Context, param: typer.CallbackParam, value: int | None) -> int | None:
        if value is not None and (value < minimum or value & (value - 1)):
            raise typer.BadParameter(
                f"{_flag(param)} must be a power of two >= {minimum} (256, 128, 64 ...), got {value}"
            )
        return value

    return check


def int_list(ctx: typer.Context, param: typer.CallbackParam, value: str | None) -> str | None:
    """A callback refusing a list that is not positive integers separated by commas (`16,32,64,64`)."""
    if value is not None and not re.fullmatch(r"\s*[1-9]\d*\s*(,\s*[1-9]\d*\s*)*", value):
        raise typer.BadParameter(
            f"{_flag(param)} must be positive integers separated by commas, e.g. 16,32,64,64, got {value!r}"
        )
    return value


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
    FRONT = "front"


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
        metavar="DIR|URL",
        help="A dataset written by `karnet ingest`: a folder, or a URL such as s3://bucket/prefix.",
    ),
]
LocalDatasetDir = Annotated[  # the commands that write into or beside a dataset, or read it as files
    str,
    typer.Argument(metavar="DIR", help="A dataset written by `karnet ingest`: a local folder (not a URL)."),
]
DatasetOut = Annotated[
    str,
    typer.Option(
        "--out",
        "-o",
        metavar="DIR|URL",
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
        help="Threads per worker for the frame work (decode, square, encode); output is identical.",
        show_default="the cores available to the process divided among --workers",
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
RayTimeout = Annotated[
    float,
    typer.Option(
        "--ray-timeout-s",
        callback=finite(above=0.0),
        help="Seconds to wait for --ray-address (or RAY_ADDRESS) to answer before giving up.",
    ),
]
AsJson = Annotated[bool, typer.Option("--json", help="Print one JSON object.")]

# --- the closed loop (eval-drive, dagger, train rl) --------------------------------------------------

RouteM = Annotated[float, typer.Option(callback=finite(above=0.0), help="Route length of an episode, m.")]
TimeLimitS = Annotated[
    float, typer.Option(callback=finite(above=0.0), help="Time limit of an episode after the hand-over, s.")
]
EvalSeed = Annotated[
    int, typer.Option(min=0, max=MAX_SEED, help="Seed of the evaluation episodes (as eval-drive's).")
]


def episode_workers(what: str) -> Any:
    """`--workers` of the commands that drive closed-loop episodes: `what` the processes run."""
    return typer.Option(
        "--workers", "-j", min=1, max=256, help=f"Processes for {what}; the same numbers for any count.",
        show_default="the cores available",
    )  # fmt: skip


TorchThreads = Annotated[
    int, typer.Option(min=1, max=256, help="CPU threads for torch (one is fastest on a 2-core CPU).")
]

# --- ROS bags ----------------------------------------------------------------------------------------

BagPaths = Annotated[
    list[Path],
    typer.Argument(metavar="BAG", help="ROS1 .bag files, ROS2 bag folders, .mcap files, or folders of them."),
]
JoinGap = Annotated[
    float,
    typer.Option(
        "--join-gap-s",
        min=0.0,
        callback=finite(at_least=0.0),
        help="Pause (s) that separates two drives in a folder.",
    ),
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
# `show_default` names the default of a fresh run, shown as `[default: ...]` (help_text.py).

Data = Annotated[
    Path,
    typer.Option(
        "--data",
        parser=dataset_location,
        metavar="DIR|URL",
        help="Dataset written by `karnet ingest`: a folder, or a URL such as s3://bucket/prefix.",
    ),
]
RunOut = Annotated[Path, typer.Option("--out", help="Run folder to create (or to continue with --resume).")]
Epochs = Annotated[
    int | None, typer.Option(min=1, help="Epochs to train.", show_default="10, or none with --max-steps")
]
MaxSteps = Annotated[int | None, typer.Option(min=1, help="Stop after this many optimiser steps.")]
BatchSize = Annotated[int | None, typer.Option(min=1, help="Windows per batch.", show_default="64")]
FrameBatchSize = Annotated[  # the autoencoder trains on single frames
    int | None, typer.Option("--batch-size", min=1, help="Frames per batch.", show_default="64")
]
Lr = Annotated[
    float | None,
    typer.Option(
        callback=finite(above=0.0), help="Adam learning rate, decayed by a cosine.", show_default="1e-3"
    ),
]
WeightDecay = Annotated[
    float | None,
    typer.Option(
        "--weight-decay",
        callback=finite(at_least=0.0),
        help="Adam's L2 penalty on the head's weights: it keeps a head on a few thousand windows from "
        "memorising the latents.",
        show_default="0.01",
    ),
]
Seed = Annotated[
    int | None,
    typer.Option(min=0, max=MAX_SEED, help="Seed of the weights and the batch order.", show_default="0"),
]
LossOpt = Annotated[
    LossName | None, typer.Option("--loss", help="Reconstruction loss.", show_default="msssim")
]
Window = Annotated[int | None, typer.Option(min=1, help="Frames per window, T.", show_default="4")]
KarnetWindow = Annotated[  # KARNet predicts the next frame: a window holds at least two
    int | None, typer.Option("--window", min=2, help="Frames per window, T.", show_default="4")
]
WindowS = Annotated[
    float | None,
    typer.Option(
        "--window-s",
        min=0.01,
        max=60.0,
        help="The window in seconds instead of --window: rounded to whole frames at the dataset's camera rate"
        " (0.6 = 12 frames at 20 Hz, 6 at 10 Hz).",
        show_default=False,
    ),
]
CheckpointEvery = Annotated[
    int | None, typer.Option(min=1, help="Steps between last.pt saves.", show_default="500")
]
Device = Annotated[DeviceName, typer.Option(help="Where to run the model.")]
LoaderWorkers = Annotated[int, typer.Option(min=0, help="Data-loader processes that read and decode frames.")]
Resume = Annotated[bool, typer.Option("--resume", help="Continue the run in --out from its last.pt.")]
