"""The waypoint training stage: the four-branch waypoint network on a frozen KARNet.

train_waypoints   windows of T frames whose last frame has driving targets (karnet_data.stages.targets);
                  the frozen KARNet's `[l̂_{t+1}, l_t]` (and the window's states where it fuses them)
                  computed once per split and cached in the run folder
                  (OUT/features-<split>.pt, karnet_models.features); L1 on the waypoints plus L1 on the
                  speed ahead; best.pt at the lowest validation loss; OUT/waypoints.png draws predicted
                  against true waypoints of six validation windows.
load_waypoint_net the trained network of a run (its checkpoint holds the frozen KARNet too), for driving.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn

from karnet_data.format.dataset import Dataset, open_dataset
from karnet_data.stages.targets import Command
from karnet_models.driving.waypoints import WaypointConfig, WaypointNet, waypoint_loss, window_losses
from karnet_models.errors import RunError, WindowError
from karnet_models.features import FeatureInput, feature_width, sees_state, window_features
from karnet_models.karnet import KARNetConfig
from karnet_models.training.config import (
    CONFIG_FILE,
    LAST_CHECKPOINT,
    DataRef,
    InitRef,
    RunConfig,
    Stage,
    TrainConfig,
)
from karnet_models.training.frozen import FeatureNetwork, karnet_network, recorded_network, start_weights
from karnet_models.training.loop import (
    FitResult,
    ProgressFn,
    StepFn,
    StepResult,
    Task,
    deterministic,
    fit,
    resolve_device,
)
from karnet_models.training.run_folder import (
    load_checkpoint,
    load_weights,
    read_run_config,
    refuse_existing_run,
    run_entry,
)
from karnet_models.training.tensorboard import add_picture
from karnet_models.windows import Batch, FrameIndex, Normaliser, StateForm, WindowDataset

log = logging.getLogger(__name__)

WAYPOINTS_PICTURE = "waypoints.png"


@dataclass(frozen=True)
class WaypointSet:
    """One split's frozen features and targets, as the training loop's samples."""

    features: Tensor  # (N, F)
    waypoints: Tensor  # (N, n, 2) m
    speed: Tensor  # (N,) m/s
    command: Tensor  # (N,) int64
    where: str

    def __len__(self) -> int:
        return len(self.command)

    def __getitem__(self, i: int) -> Batch:
        return {
            "features": self.features[i],
            "waypoints": self.waypoints[i],
            "speed_ahead": self.speed[i],
            "command": self.command[i],
        }

    def groups(self) -> npt.NDArray[np.int64]:
        return np.arange(len(self), dtype=np.int64)  # no images to cache: a plain shuffle

    def label_counts(self) -> tuple[str, npt.NDArray[np.int64]]:
        """The windows of each command (the loop's `Labelled`): a branch never validated says little."""
        return "commands", np.bincount(self.command.numpy(), minlength=len(Command)).astype(np.int64)

    def require(self, count: int, what: str) -> None:
        if len(self) < count:
            raise WindowError(
                f"{self.where}: {len(self)} window(s) with driving targets, {what} needs {count}; build a "
                "larger dataset (longer episodes) or pass a smaller --batch-size"
            )


def waypoint_step(config: WaypointConfig) -> StepFn:
    def step(model: nn.Module, batch: Batch) -> StepResult:
        if not isinstance(model, WaypointNet):
            raise TypeError("waypoint_step needs a WaypointNet")
        device = model.feature_mean.device
        predicted = model(batch["features"].to(device), batch["command"].to(device))
        loss = waypoint_loss(
            predicted, batch["waypoints"].to(device), batch["speed_ahead"].to(device), config.speed_weight
        )
        return StepResult(loss, len(batch["command"]))

    return step


def split_set(
    net: WaypointNet, dataset: Dataset, split: str, *, window: int, normaliser: Normaliser, index: FrameIndex,
    cache_dir: Path,
) -> WaypointSet:  # fmt: skip
    """The features (cached in cache_dir) and targets of every window of `split` that has targets."""
    windows = WindowDataset(
        dataset, split, window=window, normaliser=normaliser, images=False, index=index, targets=True
    )
    if net.features is None and net.config.input is not FeatureInput.EKF:
        raise RunError("the waypoint network has no frozen KARNet")
    features = window_features(
        net.frozen, dataset, windows, normaliser=normaliser, cache_dir=cache_dir
    ).features
    targets = windows.targets
    if targets is None:
        raise WindowError(f"{dataset.where}: no driving targets were read")
    last = windows.starts + window - 1
    return WaypointSet(
        features,
        torch.tensor(targets.waypoints[last], dtype=torch.float32).view(-1, net.config.n_waypoints, 2),
        torch.tensor(targets.speed_ahead_mps[last], dtype=torch.float32),
        torch.tensor(targets.command[last], dtype=torch.int64),
        where=f"{dataset.where} ({split})",
    )


@run_entry
def train_waypoints(
    data: Path,
    out: Path,
    *,
    karnet: Path | None,
    train: TrainConfig,
    state: StateForm | None = None,
    device: str = "auto",
    resume: bool = False,
    on_progress: ProgressFn | None = None,
    init: InitRef | None = None,
    states: Path | None = None,
) -> FitResult:
    """Train the waypoint network's branches on the frozen KARNet of `karnet` (a karnet run), or without
    `karnet` on the window's EKF states of `state` alone (the baseline: what the images add). `states`, a
    states-alone run on the same data: a fused head gets a state branch that starts as that network."""
    dataset = open_dataset(data)
    refuse_existing_run(out, resume)  # before extracting anything into it
    if karnet is not None:
        source = karnet_network(karnet, read_run_config(karnet, expect=Stage.KARNET, flag="--karnet"))
    elif resume and (out / CONFIG_FILE).is_file():
        stored = read_run_config(out, expect=Stage.WAYPOINTS, flag="--out")
        recorded = stored.model_of(WaypointConfig)
        ekf = recorded.input is FeatureInput.EKF
        source = recorded_network(stored, None if ekf else recorded.karnet or KARNetConfig())
    elif state is not None:
        source = FeatureNetwork(None, Normaliser.from_dataset(dataset, state), {})
    else:
        raise RunError(
            "--karnet is required: pass the --out of `karnet train karnet` (or --state alone for the EKF "
            "state baseline)"
        )
    normaliser = source.normaliser
    if source.karnet is None:  # the states alone
        width = feature_width(FeatureInput.EKF, None, train.window)
        model = WaypointConfig(in_features=width, input=FeatureInput.EKF)
    else:  # [l̂, l_t (, T x [s^c, s^p])]
        width = feature_width(FeatureInput.KARNET, source.karnet, train.window)
        if states is not None and not sees_state(source.karnet):
            raise RunError(f"--states {states}: the KARNet fuses no state, so its head has no state branch")
        resumed_branch, resumed_states = _resumed_branch(out, resume)
        states = states or resumed_states  # a resume without --states starts where the run started
        branch = states is not None or resumed_branch
        model = WaypointConfig(in_features=width, karnet=source.karnet, state_branch=branch)
    if states is not None and source.karnet is None:
        raise RunError(f"--states {states}: a states-alone head has no second state branch; pass --karnet")
    parents = source.parents | ({"states": str(states)} if states is not None else {})
    restarting = resume and (out / LAST_CHECKPOINT).is_file()  # else the head starts afresh, resumed or not
    start = states or (Path(parents["states"]) if model.state_branch and "states" in parents else None)
    alone = _states_alone(start, normaliser, train.window) if start is not None and not restarting else None
    config = RunConfig(
        stage=Stage.WAYPOINTS, train=train, data=DataRef.of(dataset, normaliser), model=model,
        parents=parents, init=init,
    )  # fmt: skip
    deterministic(train.seed)
    net = WaypointNet(model)
    start_weights(net, net.features, source, out, resume=resume)
    torch_device = resolve_device(device)
    net.to(torch_device)
    index = FrameIndex(dataset, normaliser.state, targets=True)
    sets = [
        split_set(net, dataset, s, window=train.window, normaliser=normaliser, index=index, cache_dir=out)
        for s in ("train", "validation")
    ]
    if len(sets[0]):
        net.set_scaling(sets[0].features.to(torch_device))
    if alone is not None:
        try:
            net.start_states_from(alone.to(torch_device))
        except ValueError as e:
            raise RunError(f"--states {start}: {e}") from e
    task = Task(
        config, net, net.head_parameters(), waypoint_step(model), sets[0], sets[1], unused=True,
        validate_start=alone is not None,  # best.pt is never worse on validation than the states alone
    )  # fmt: skip
    result = fit(task, out, device=torch_device, resume=resume, on_progress=on_progress)
    draw_waypoints(net, sets[1] if len(sets[1]) else sets[0], out / WAYPOINTS_PICTURE)
    add_picture(out, out / WAYPOINTS_PICTURE, result.steps)  # also in the TensorBoard events
    return result


def _resumed_branch(out: Path, resume: bool) -> tuple[bool, Path | None]:
    """Whether the run being resumed has a state branch, and the states-alone run (--states) it started
    from: it keeps both without --states again."""
    if not (resume and (out / CONFIG_FILE).is_file()):
        return False, None
    stored = read_run_config(out, expect=Stage.WAYPOINTS, flag="--out")
    states = stored.parents.get("states")
    return stored.model_of(WaypointConfig).state_branch, Path(states) if states is not None else None


def _states_alone(states: Path, normaliser: Normaliser, window: int) -> WaypointNet:
    """The states-alone network of run `states`, where the fused head's state branch starts: it must have
    read the same states (form, window; the scaling is checked once the train features are known)."""
    stored = read_run_config(states, expect=Stage.WAYPOINTS, flag="--states")
    if stored.model_of(WaypointConfig).input is not FeatureInput.EKF:
        raise RunError(f"--states {states}: not a states-alone run; train one with `train waypoints --state`")
    if stored.data.normaliser.state is not normaliser.state or stored.train.window != window:
        raise RunError(
            f"--states {states}: it read {stored.data.normaliser.state} states over {stored.train.window} "
            f"frames, this head {normaliser.state} over {window}; train it with the KARNet's form and --window"
        )
    return load_waypoint_net(states)[0]


@torch.no_grad()
def window_errors(run: Path, data: Path, split: str = "test") -> npt.NDArray[np.float64]:
    """The trained network of `run` on every window of `split` with driving targets: (N,) each window's
    loss (L1 on the waypoints, metres, plus the weighted L1 on the speed), in the dataset's window order.
    The split's features are cached in the run folder, as the train and validation ones are."""
    net, config = load_waypoint_net(run)
    dataset = open_dataset(data)
    normaliser = config.data.normaliser
    index = FrameIndex(dataset, normaliser.state, targets=True)
    samples = split_set(
        net, dataset, split, window=config.train.window, normaliser=normaliser, index=index, cache_dir=run
    )
    predicted = net(samples.features, samples.command)
    losses = window_losses(predicted, samples.waypoints, samples.speed, net.config.speed_weight)
    return np.asarray(losses.double().numpy(), dtype=np.float64)


@torch.no_grad()
def draw_waypoints(net: WaypointNet, samples: WaypointSet, path: Path) -> None:
    """Predicted against true waypoints of six windows spread over `samples`, in the car's frame."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    picked = sorted({round(i * (len(samples) - 1) / 5) for i in range(6)})
    net.eval()
    device = net.feature_mean.device
    features, command = samples.features[picked].to(device), samples.command[picked].to(device)
    predicted, speed = (t.cpu().numpy() for t in net(features, command))
    fig = Figure(figsize=(9, 6), layout="constrained")
    for k, i in enumerate(picked):
        ax = fig.add_subplot(2, 3, k + 1)
        true = np.vstack([[0.0, 0.0], samples.waypoints[i].numpy()])
        guess = np.vstack([[0.0, 0.0], predicted[k]])
        ax.plot(-true[:, 1], true[:, 0], "o-", label="true")  # x forward (up), y left (drawn left)
        ax.plot(-guess[:, 1], guess[:, 0], "s--", label="predicted")
        ax.set_aspect("equal", adjustable="datalim")
        name = Command(int(samples.command[i])).name.lower()
        ax.set_title(
            f"window {i} ({name}): {float(samples.speed[i]):.1f} / {float(speed[k]):.1f} m/s", fontsize=8
        )
        ax.set_xlabel("right, m")
        ax.set_ylabel("forward, m")
    fig.axes[0].legend(fontsize=8)
    fig.suptitle("waypoints in the car's frame: true and predicted (speed ahead: true / predicted)")
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=100)


def load_waypoint_net(run_dir: Path) -> tuple[WaypointNet, RunConfig]:
    """The trained network of a `karnet train waypoints` run (best.pt, else last.pt), in eval mode."""
    config = read_run_config(run_dir, expect=Stage.WAYPOINTS, flag="--model")
    net = WaypointNet(config.model_of(WaypointConfig))
    load_weights(net, load_checkpoint(run_dir), run_dir)
    return net.eval(), config
