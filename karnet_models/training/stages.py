"""The three training stages as Tasks for the shared loop, and their entry points.

train_autoencoder   single frames, reconstruction loss (MS-SSIM or MSE)
train_karnet        windows of T frames; the AE from an `ae` run (not frozen) plus the GRU; loss on
                    every predicted frame 2..T
train_classifier    windows of T frames; a frozen KARNet (or none, for `--input ekf`) and the MLP
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from karnet_data.errors import DatasetError
from karnet_data.format.dataset import Dataset, open_dataset
from karnet_models.autoencoder import Autoencoder, AutoencoderConfig
from karnet_models.classifier import ActionClassifier, ClassifierConfig, ClassifierInput, in_features
from karnet_models.errors import RunError
from karnet_models.karnet import Fusion, KARNet, KARNetConfig
from karnet_models.losses import reconstruction_loss
from karnet_models.training.config import CONFIG_FILE, DataRef, RunConfig, Stage, TrainConfig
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
from karnet_models.training.run_folder import load_checkpoint, load_weights, read_run_config
from karnet_models.windows import Batch, Normaliser, WindowDataset

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class Runtime:
    """How a run executes; not part of its config (results do not depend on it on one device)."""

    device: str = "auto"
    workers: int = 0


def _device(model: nn.Module) -> torch.device:
    return next(model.parameters()).device


def _inputs(batch: Batch, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """uint8 frames -> float in [0, 1] on the device (4x less to copy than floats), and the states."""
    frames = batch["frames"].to(device, non_blocking=True).float().div_(255.0)
    return frames, batch["state_c"].to(device), batch["state_p"].to(device)


# ---- step functions ------------------------------------------------------------------------------------


def autoencoder_step(config: TrainConfig) -> StepFn:
    def step(model: nn.Module, batch: Batch) -> StepResult:
        frames = _inputs(batch, _device(model))[0].flatten(0, 1)  # (B, 1, 1, H, W) -> (B, 1, H, W)
        return StepResult(reconstruction_loss(config.loss, model(frames), frames), len(frames))

    return step


def karnet_step(config: TrainConfig) -> StepFn:
    def step(model: nn.Module, batch: Batch) -> StepResult:
        frames, state_c, state_p = _inputs(batch, _device(model))  # (B, T, 1, H, W), (B, T, 4) x2
        if not isinstance(model, KARNet):
            raise TypeError("karnet_step needs a KARNet")
        predicted = model.predict_frames(frames, state_c, state_p)  # (B, T-1, 1, H, W)
        loss = reconstruction_loss(config.loss, predicted.flatten(0, 1), frames[:, 1:].flatten(0, 1))
        return StepResult(loss, len(frames))

    return step


def classifier_step(model: nn.Module, batch: Batch) -> StepResult:
    frames, state_c, state_p = _inputs(batch, _device(model))
    labels = batch["label"].to(_device(model))
    logits = model(frames, state_c, state_p)  # (B, 9)
    correct = int((logits.argmax(dim=1) == labels).sum())
    return StepResult(F.cross_entropy(logits, labels), len(labels), correct)


# ---- pictures --------------------------------------------------------------------------------------------


def _autoencoder_picture(model: nn.Module, batch: Batch, path: Path) -> None:
    from karnet_models.plots import frame_strip

    frames = _inputs(batch, _device(model))[0].flatten(0, 1)  # (N, 1, H, W)
    rows = [("frame", frames[:, 0].cpu().numpy()), ("reconstruction", model(frames)[:, 0].cpu().numpy())]
    frame_strip(rows, path, title="autoencoder: frames and reconstructions")


def _karnet_picture(model: nn.Module, batch: Batch, path: Path) -> None:
    from karnet_models.plots import frame_strip

    if not isinstance(model, KARNet):
        raise TypeError("_karnet_picture needs a KARNet")
    frames, state_c, state_p = _inputs(batch, _device(model))
    predicted = model.predict_frames(frames, state_c, state_p)  # (N, T-1, 1, H, W)
    rows = []
    for i in range(min(3, len(frames))):
        rows += [
            (f"window {i}: true", frames[i, 1:, 0].cpu().numpy()),
            ("predicted", predicted[i, :, 0].cpu().numpy()),
        ]
    frame_strip(rows, path, title=f"KARNet ({model.config.fusion}): frames 2..T and their predictions")


# ---- building runs -------------------------------------------------------------------------------------


def _data_ref(dataset: Dataset, normaliser: Normaliser | None = None) -> DataRef:
    return DataRef(
        path=str(dataset.root.resolve()),
        version_id=dataset.version_id,
        recipe_id=dataset.recipe_id,
        normaliser=normaliser or Normaliser.from_dataset(dataset),
    )


def _check_images(dataset: Dataset, config: AutoencoderConfig) -> None:
    image = dataset.info.image
    size = (image.height, image.width, image.channels)
    wanted = (config.image_size, config.image_size, config.in_channels)
    if size != wanted:
        raise DatasetError(
            f"{dataset.root}: frames are {size[0]}x{size[1]} with {size[2]} channel(s), the autoencoder takes "
            f"{wanted[0]}x{wanted[1]} with {wanted[2]}; build the dataset with 256x256 grayscale images"
        )


def _splits(
    dataset: Dataset, config: RunConfig, *, window: int, images: bool = True
) -> tuple[WindowDataset, WindowDataset]:
    train = WindowDataset(dataset, "train", window=window, normaliser=config.data.normaliser, images=images)
    val = WindowDataset(
        dataset, "val", window=window, normaliser=config.data.normaliser, images=images, index=train.index
    )
    return train, val


def _stored(out: Path, stage: Stage, flag: str) -> RunConfig:
    """The config of the run being resumed (where a parent flag was left out)."""
    if not (out / CONFIG_FILE).is_file():
        raise RunError(f"{flag} is required (there is no run in {out} to resume)")
    return read_run_config(out, expect=stage, flag="--out")


def train_autoencoder(
    data: Path,
    out: Path,
    *,
    train: TrainConfig,
    model: AutoencoderConfig | None = None,
    runtime: Runtime | None = None,
    resume: bool = False,
    on_progress: ProgressFn | None = None,
) -> FitResult:
    """Pre-train the autoencoder on single frames of the train split."""
    runtime = runtime or Runtime()
    model = model or AutoencoderConfig()
    dataset = open_dataset(data)
    _check_images(dataset, model)
    train = dataclasses.replace(train, window=1)
    config = RunConfig(stage=Stage.AE, train=train, data=_data_ref(dataset), autoencoder=model)
    deterministic(train.seed)  # the initial weights follow the seed
    net = Autoencoder(model)
    train_set, val_set = _splits(dataset, config, window=1)
    task = Task(
        config, net, list(net.parameters()), autoencoder_step(train), train_set, val_set, _autoencoder_picture
    )
    return _fit(task, out, runtime, resume, on_progress)


def train_karnet(
    data: Path,
    out: Path,
    *,
    ae: Path | None,
    fusion: Fusion,
    train: TrainConfig,
    runtime: Runtime | None = None,
    resume: bool = False,
    on_progress: ProgressFn | None = None,
) -> FitResult:
    """Train the autoencoder of an `ae` run together with the GRU (the autoencoder is not frozen)."""
    dataset = open_dataset(data)
    if ae is not None:
        parent = read_run_config(ae, expect=Stage.AE, flag="--ae")
        ae_config, parents = parent.autoencoder or AutoencoderConfig(), {"ae": str(ae)}
    elif resume:
        stored = _stored(out, Stage.KARNET, "--ae")
        ae_config, parents = (stored.karnet or KARNetConfig()).autoencoder, stored.parents
    else:
        raise RunError("--ae is required: pass the --out of `karnet train ae`")
    _check_images(dataset, ae_config)
    if train.window < 2:
        raise RunError(f"--window {train.window}: KARNet predicts the next frame, give at least 2 frames")
    model = KARNetConfig(autoencoder=ae_config, fusion=fusion)
    config = RunConfig(
        stage=Stage.KARNET, train=train, data=_data_ref(dataset), karnet=model, parents=parents
    )
    deterministic(train.seed)
    net = KARNet(model)
    if ae is not None and not resume:
        load_weights(net.autoencoder, load_checkpoint(ae), ae)
    train_set, val_set = _splits(dataset, config, window=train.window)
    task = Task(config, net, list(net.parameters()), karnet_step(train), train_set, val_set, _karnet_picture)
    return _fit(task, out, runtime or Runtime(), resume, on_progress)


def train_classifier(
    data: Path,
    out: Path,
    *,
    karnet: Path | None,
    input: ClassifierInput = ClassifierInput.KARNET,
    train: TrainConfig,
    runtime: Runtime | None = None,
    resume: bool = False,
    on_progress: ProgressFn | None = None,
) -> FitResult:
    """Train the MLP on features of a frozen KARNet (`karnet`, `latent`) or on the EKF states (`ekf`)."""
    dataset = open_dataset(data)
    karnet_config: KARNetConfig | None = None
    normaliser: Normaliser | None = None
    parents: dict[str, str] = {}
    if input is not ClassifierInput.EKF:
        if karnet is not None:
            # the frozen KARNet sees states normalised as in its own training: keep its normaliser
            parent = read_run_config(karnet, expect=Stage.KARNET, flag="--karnet")
            karnet_config, normaliser, parents = (
                parent.karnet,
                parent.data.normaliser,
                {"karnet": str(karnet)},
            )
            if parent.data.version_id != dataset.version_id:
                log.warning(
                    "%s was trained on dataset %s, the classifier trains on %s",
                    karnet,
                    parent.data.version_id[:12],
                    dataset.version_id[:12],
                )
        elif resume:
            stored = _stored(out, Stage.CLASSIFIER, "--karnet")
            karnet_config = (stored.classifier or ClassifierConfig()).karnet
            normaliser, parents = stored.data.normaliser, stored.parents
        else:
            raise RunError(f"--input {input} needs --karnet: pass the --out of `karnet train karnet`")
        _check_images(dataset, (karnet_config or KARNetConfig()).autoencoder)
    model = ClassifierConfig(
        input=input, in_features=in_features(input, karnet_config, train.window), karnet=karnet_config
    )
    config = RunConfig(
        stage=Stage.CLASSIFIER,
        train=train,
        data=_data_ref(dataset, normaliser),
        classifier=model,
        parents=parents,
    )
    deterministic(train.seed)
    net = ActionClassifier(model)
    if net.features is not None and karnet is not None and not resume:
        load_weights(net.features, load_checkpoint(karnet), karnet)
    train_set, val_set = _splits(
        dataset, config, window=train.window, images=input is not ClassifierInput.EKF
    )
    task = Task(config, net, list(net.head.parameters()), classifier_step, train_set, val_set)
    return _fit(task, out, runtime or Runtime(), resume, on_progress)


def _fit(task: Task, out: Path, runtime: Runtime, resume: bool, on_progress: ProgressFn | None) -> FitResult:
    return fit(
        task,
        out,
        device=resolve_device(runtime.device),
        workers=runtime.workers,
        resume=resume,
        on_progress=on_progress,
    )


def build_model(config: RunConfig) -> nn.Module:
    """The model of a run, untrained; load its weights with `load_weights`."""
    builders: dict[Stage, Callable[[], nn.Module]] = {
        Stage.AE: lambda: Autoencoder(config.autoencoder or AutoencoderConfig()),
        Stage.KARNET: lambda: KARNet(config.karnet or KARNetConfig()),
        Stage.CLASSIFIER: lambda: ActionClassifier(config.classifier or ClassifierConfig()),
    }
    return builders[config.stage]()
