"""The autoencoder, KARNet and classifier stages as Tasks for the shared loop, and their entry points
(the waypoint stage is in waypoints.py; registry.py resolves and dispatches all of them).

train_autoencoder   single frames, reconstruction loss (MS-SSIM or MSE); the decoder's mean-frame offset
                    is set from the train split before the first step
train_karnet        windows of W frames; the AE from an `ae` run (trained along, or frozen) plus the GRU,
                    fed the EKF state in the chosen form (paper or ego); loss on every predicted frame
                    2..W, the last `horizon` of them predicted open loop
train_classifier    the MLP on features of windows of T frames, computed once per split from a frozen
                    KARNet (or autoencoder, for `--input latent`; none for `--input ekf`) and cached in
                    the run folder; class-weighted cross-entropy, best.pt at the best val balanced accuracy

Frames are read at the autoencoder's size (resized at load when the dataset's are larger).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from karnet_data.errors import DatasetError
from karnet_data.format.dataset import Dataset, open_dataset
from karnet_models import metrics
from karnet_models.autoencoder import Autoencoder, AutoencoderConfig
from karnet_models.classifier import ActionClassifier, ClassifierConfig, ClassifierInput, in_features
from karnet_models.errors import RunError
from karnet_models.features import FeatureSet, split_features
from karnet_models.karnet import Fusion, KARNet, KARNetConfig, Predict
from karnet_models.losses import reconstruction_loss
from karnet_models.metrics import ClassWeights
from karnet_models.quality import mean_train_frame
from karnet_models.training.config import (
    CONFIG_FILE,
    LAST_CHECKPOINT,
    DataRef,
    InitRef,
    RunConfig,
    Stage,
    TrainConfig,
)
from karnet_models.training.finetune import init_model
from karnet_models.training.frozen import feature_network, start_weights
from karnet_models.training.loop import (
    FitResult,
    ProgressFn,
    Select,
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
from karnet_models.windows import Batch, FrameIndex, StateForm, WindowDataset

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
    """The loss on every predicted frame 2..W of a window of W frames: the first W - horizon from the
    true frame before them, the last `horizon` open loop (`KARNet.rollout`); plus, while the autoencoder
    learns too, `reconstruction_weight` times its reconstruction of the W frames, so that the encoder and
    decoder keep to pictures while the GRU pulls on them. With `latent_loss` (a frozen autoencoder) the
    loss is MSE between the predicted latents and the encoder's latents of the true frames."""

    def step(model: nn.Module, batch: Batch) -> StepResult:
        frames, state_c, state_p = _inputs(batch, _device(model))  # (B, W, 1, H, W), (B, W, 4) x2
        if not isinstance(model, KARNet):
            raise TypeError("karnet_step needs a KARNet")
        rebuild = config.reconstruction_weight > 0 and not model.frozen_autoencoder
        seen = frames if rebuild or config.latent_loss else frames[:, :-1]  # the last: only a target
        with torch.set_grad_enabled(torch.is_grad_enabled() and not model.frozen_autoencoder):
            latents = model.encode(seen)  # (B, W or W-1, L)
        context = frames.shape[1] - config.horizon
        w = frames.shape[1] - 1
        predicted = model.rollout(latents[:, :w], state_c[:, :w], state_p[:, :w], context=context)
        if config.latent_loss:
            target = latents[:, 1:]
            if config.relative_loss:
                return StepResult(
                    relative_mse(predicted, target, latent_copy(latents[:, :w], context)), len(frames)
                )
            return StepResult(F.mse_loss(predicted, target), len(frames))
        decoded = model.autoencoder.decode(predicted.flatten(0, 1))  # frames 2..W
        loss = reconstruction_loss(config.loss, decoded, frames[:, 1:].flatten(0, 1))
        if rebuild:
            own = model.autoencoder.decode(latents.flatten(0, 1))
            weight = config.reconstruction_weight
            loss = loss + weight * reconstruction_loss(config.loss, own, frames.flatten(0, 1))
        return StepResult(loss, len(frames))

    return step


def latent_copy(latents: Tensor, context: int) -> Tensor:
    """What "nothing changes" predicts at each step of `KARNet.rollout`: (B, T, L) -> (B, T, L), the
    latent read at each of the first `context` steps, then the last of them held."""
    held = latents[:, context - 1 : context].expand(-1, latents.shape[1] - context, -1)
    return torch.cat([latents[:, :context], held], dim=1)


def relative_mse(predicted: Tensor, target: Tensor, copy: Tensor) -> Tensor:
    """The mean over steps of each step's MSE over the copy's MSE at that step (the batch's, no gradient):
    1 is as good as the copy at every horizon, below 1 better."""
    mse = (predicted - target).square().mean(dim=(0, 2))  # (T,)
    floor = (copy - target).square().mean(dim=(0, 2)).detach().clamp_min(1e-12)
    return (mse / floor).mean()


def classifier_step(weights: Tensor) -> StepFn:
    """Cross-entropy weighted per class, summed and divided by the batch size (not by the summed weights:
    a validation batch of classes the train split lacks, weight 0, must not divide by zero)."""

    def step(model: nn.Module, batch: Batch) -> StepResult:
        if not isinstance(model, ActionClassifier):
            raise TypeError("classifier_step needs an ActionClassifier")
        device = _device(model)
        features, labels = batch["features"].to(device), batch["label"].to(device)
        logits = model.classify(features)  # (B, 9)
        loss = F.cross_entropy(logits, labels, weight=weights.to(device), reduction="sum") / len(labels)
        predicted = logits.argmax(dim=1)
        correct = int((predicted == labels).sum())
        return StepResult(loss, len(labels), correct, predicted, labels)

    return step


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


def _check_images(dataset: Dataset, config: AutoencoderConfig) -> None:
    """The frames must have the autoencoder's channels and at least its side (larger ones are resized)."""
    image = dataset.info.image
    side = config.image_size
    if image.channels != config.in_channels or min(image.height, image.width) < side:
        raise DatasetError(
            f"{dataset.where}: frames are {image.height}x{image.width} with {image.channels} channel(s), the "
            f"autoencoder takes {side}x{side} with {config.in_channels}; pass a smaller --image-size or "
            "build the dataset with larger grayscale images"
        )


def _splits(
    dataset: Dataset, config: RunConfig, *, window: int, size: int
) -> tuple[WindowDataset, WindowDataset]:
    """Train and val windows, states as the run's normaliser says, frames at the model's `size`."""
    normaliser = config.data.normaliser
    train = WindowDataset(dataset, "train", window=window, normaliser=normaliser, image_size=size)
    val = WindowDataset(
        dataset, "validation", window=window, normaliser=normaliser, image_size=size, index=train.index
    )
    return train, val


def _stored(out: Path, stage: Stage, flag: str) -> RunConfig:
    """The config of the run being resumed (where a parent flag was left out)."""
    if not (out / CONFIG_FILE).is_file():
        raise RunError(f"{flag} is required (there is no run in {out} to resume)")
    return read_run_config(out, expect=stage, flag="--out")


@run_entry
def train_autoencoder(
    data: Path,
    out: Path,
    *,
    train: TrainConfig,
    model: AutoencoderConfig | None = None,
    runtime: Runtime | None = None,
    resume: bool = False,
    on_progress: ProgressFn | None = None,
    init: InitRef | None = None,
) -> FitResult:
    """Pre-train the autoencoder on single frames of the train split."""
    runtime = runtime or Runtime()
    model = model or AutoencoderConfig()
    dataset = open_dataset(data)
    _check_images(dataset, model)
    train = dataclasses.replace(train, window=1)
    config = RunConfig(stage=Stage.AE, train=train, data=DataRef.of(dataset), model=model, init=init)
    deterministic(train.seed)  # the initial weights follow the seed
    net = Autoencoder(model)
    train_set, val_set = _splits(dataset, config, window=1, size=model.image_size)
    if model.mean_offset and len(train_set):  # a resume from last.pt then restores the same values
        net.set_mean_frame(mean_train_frame(dataset, model.image_size))
    task = Task(
        config, net, list(net.parameters()), autoencoder_step(train), train_set, val_set, _autoencoder_picture
    )
    return _fit(task, out, runtime, resume, on_progress)


@run_entry
def train_karnet(
    data: Path,
    out: Path,
    *,
    ae: Path | None,
    fusion: Fusion,
    train: TrainConfig,
    state: StateForm = StateForm.PAPER,
    predict: Predict = Predict.CHANGE,
    runtime: Runtime | None = None,
    resume: bool = False,
    on_progress: ProgressFn | None = None,
    init: InitRef | None = None,
) -> FitResult:
    """Train the GRU on the autoencoder of an `ae` run (trained with it, or frozen with
    `train.freeze_autoencoder`), the EKF state entering in `state` form, the last `train.horizon` frames
    of each window predicted open loop; `predict` is the form of the prediction (karnet.Predict)."""
    dataset = open_dataset(data)
    if ae is not None:
        parent = read_run_config(ae, expect=Stage.AE, flag="--ae")
        ae_config, parents = parent.model_of(AutoencoderConfig), {"ae": str(ae)}
    elif resume:
        stored = _stored(out, Stage.KARNET, "--ae")
        ae_config, parents = stored.model_of(KARNetConfig).autoencoder, stored.parents
    elif init is not None:  # --init: the whole KARNet, its autoencoder too, from that run (training.finetune)
        ae_config, parents = init_model(init, KARNetConfig).autoencoder, {}
    else:
        raise RunError("--ae is required: pass the --out of `karnet train ae`")
    _check_images(dataset, ae_config)
    if train.window < 2:
        raise RunError(f"--window {train.window}: KARNet predicts the next frame, give at least 2 frames")
    model = KARNetConfig(autoencoder=ae_config, fusion=fusion, state=state, predict=predict)
    config = RunConfig(
        stage=Stage.KARNET, train=train, data=DataRef.of(dataset, state=state), model=model, parents=parents,
        init=init,
    )  # fmt: skip
    deterministic(train.seed)
    net = KARNet(model)
    parent_ae = ae or (Path(parents["ae"]) if "ae" in parents else None)
    if parent_ae is not None and not (resume and (out / LAST_CHECKPOINT).is_file()):
        # a run that starts afresh (a resume stopped before its first last.pt too) starts from --ae
        load_weights(net.autoencoder, load_checkpoint(parent_ae), parent_ae)
    trained = list(net.parameters())
    if train.freeze_autoencoder:  # the GRU and its two layers learn; the pictures stay the ae run's
        net.frozen_autoencoder = True
        net.autoencoder.requires_grad_(False)
        trained = [p for name, p in net.named_parameters() if not name.startswith("autoencoder.")]
    train_set, val_set = _splits(dataset, config, window=train.window, size=ae_config.image_size)
    task = Task(config, net, trained, karnet_step(train), train_set, val_set, _karnet_picture)
    return _fit(task, out, runtime or Runtime(), resume, on_progress)


@run_entry
def train_classifier(
    data: Path,
    out: Path,
    *,
    karnet: Path | None,
    ae: Path | None = None,
    input: ClassifierInput = ClassifierInput.KARNET,
    state: StateForm | None = None,
    class_weights: ClassWeights = ClassWeights.BALANCED,
    label_ahead_s: float = 0.0,
    train: TrainConfig,
    runtime: Runtime | None = None,
    resume: bool = False,
    on_progress: ProgressFn | None = None,
    init: InitRef | None = None,
) -> FitResult:
    """Train the MLP on features of a frozen KARNet (`karnet`), of an autoencoder (`latent`, from an ae or
    a karnet run) or on the window's EKF states (`ekf`, in `state`); features once per split, cached.
    `label_ahead_s`: the class to predict is the action that many seconds after each window's last frame."""
    dataset = open_dataset(data)
    runtime = runtime or Runtime()
    stored = _stored(out, Stage.CLASSIFIER, "--karnet") if resume else None
    refuse_existing_run(out, resume)  # before extracting anything into it
    source = feature_network(dataset, input, karnet=karnet, ae=ae, state=state, stored=stored)
    model = ClassifierConfig(
        input=input,
        in_features=in_features(input, source.karnet, train.window),
        karnet=source.karnet,
        class_weights=class_weights,
        label_ahead_s=label_ahead_s,
    )
    config = RunConfig(
        stage=Stage.CLASSIFIER,
        train=train,
        data=DataRef.of(dataset, source.normaliser),
        model=model,
        parents=source.parents,
        init=init,
    )
    deterministic(train.seed)
    net = ActionClassifier(model)
    start_weights(net, net.features, source, out, resume=resume)
    net.to(resolve_device(runtime.device))
    normaliser = source.normaliser
    index = FrameIndex(dataset, normaliser.state)
    splits = [
        split_features(
            net.frozen,
            dataset,
            s,
            window=train.window,
            normaliser=normaliser,
            cache_dir=out,
            index=index,
            label_ahead_s=label_ahead_s,
        )
        for s in ("train", "validation")
    ]
    net.set_scaling(splits[0].features.to(_device(net)))
    weights = torch.tensor(
        metrics.class_weights(splits[0].labels.numpy(), class_weights), dtype=torch.float32
    )
    log.info("%s: class weights %s", out, [round(float(w), 3) for w in weights])
    train_set, val_set = (FeatureSet(f, where=f"{data} ({f.split})") for f in splits)
    task = Task(
        config, net, net.head_parameters(), classifier_step(weights), train_set, val_set,
        select=Select.BALANCED_ACCURACY,
    )  # fmt: skip
    return _fit(task, out, runtime, resume, on_progress)


def _fit(task: Task, out: Path, runtime: Runtime, resume: bool, on_progress: ProgressFn | None) -> FitResult:
    return fit(
        task,
        out,
        device=resolve_device(runtime.device),
        workers=runtime.workers,
        resume=resume,
        on_progress=on_progress,
    )
