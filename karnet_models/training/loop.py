"""The one training loop the three stages share, its checkpoints and its run folders.

A stage is a `Task`: a model, the parameters to optimise, a step function `(model, batch) -> StepResult`
and the window datasets. `fit` runs `train_one_epoch` and `evaluate` (the torchvision-references split)
with Adam and a cosine schedule, and keeps the run folder:

    RUN/config.json   stage, the whole RunConfig, dataset version and recipe ids, parent runs
    RUN/metrics.csv   one row per training step and per evaluation
    RUN/last.pt       weights, optimiser, scheduler, position (epoch, step), RNG state, config
    RUN/best.pt       the same at the lowest validation loss
    RUN/loss.png, RUN/frames.png

Checkpoints hold only tensors and plain containers, so `torch.load(..., weights_only=True)` reads them.
The batch order is a function of (seed, epoch), and a checkpoint records how far into its epoch it was,
so a run stopped and resumed ends with the same weights as one that never stopped.
"""

from __future__ import annotations

import csv
import dataclasses
import enum
import json
import logging
import math
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from torch.optim.lr_scheduler import LRScheduler
from torch.utils.data import DataLoader

from karnet_data.config import canonical_json, from_dict, to_dict
from karnet_data.errors import ConfigError, KarnetError
from karnet_models.autoencoder import AutoencoderConfig
from karnet_models.classifier import ClassifierConfig
from karnet_models.errors import RunError
from karnet_models.karnet import KARNetConfig
from karnet_models.losses import Loss
from karnet_models.windows import Batch, Normaliser, WindowBatches, WindowDataset, collate_windows

log = logging.getLogger(__name__)

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
LAST_CHECKPOINT = "last.pt"
BEST_CHECKPOINT = "best.pt"
LOSS_PICTURE = "loss.png"
FRAMES_PICTURE = "frames.png"
METRICS_COLUMNS = ("step", "epoch", "phase", "loss", "accuracy", "lr")  # epoch: the one being trained
CHECKPOINT_FORMAT = 1


class Stage(enum.StrEnum):
    AE = "ae"
    KARNET = "karnet"
    CLASSIFIER = "classifier"


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    epochs: int | None = 10  # training stops at `epochs` or `max_steps`, whichever comes first
    max_steps: int | None = None
    batch_size: int = 64
    lr: float = 1e-3
    lr_final: float = 1e-5  # cosine decay from lr to lr_final over the planned steps
    seed: int = 0
    window: int = 4  # frames per window (the autoencoder trains on single frames)
    loss: Loss = Loss.MSSSIM  # reconstruction loss of ae and karnet; the classifier uses cross-entropy
    checkpoint_every: int = 500  # steps between last.pt saves (and at every epoch end)
    bucket_row_groups: int = 8  # row groups shuffled together (see WindowBatches)

    def __post_init__(self) -> None:
        if self.epochs is None and self.max_steps is None:
            raise ConfigError("give --epochs or --max-steps (or both)")
        for name in ("epochs", "max_steps", "batch_size", "window", "checkpoint_every"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be at least 1, got {value}")
        if not self.lr > 0 or self.lr_final < 0:
            raise ConfigError(
                f"--lr must be positive and lr_final non-negative, got {self.lr}, {self.lr_final}"
            )


@dataclass(frozen=True, kw_only=True)
class DataRef:
    path: str
    version_id: str
    recipe_id: str
    normaliser: Normaliser  # the train-split statistics the EKF states were normalised with


@dataclass(frozen=True, kw_only=True)
class RunConfig:
    stage: Stage
    train: TrainConfig
    data: DataRef
    autoencoder: AutoencoderConfig | None = None
    karnet: KARNetConfig | None = None
    classifier: ClassifierConfig | None = None
    parents: dict[str, str] = field(default_factory=dict)  # stage -> run folder it started from


@dataclass(frozen=True)
class StepResult:
    loss: Tensor  # scalar; differentiable in training
    count: int  # samples in the batch
    correct: int | None = None  # classifier only


StepFn = Callable[[nn.Module, Batch], StepResult]
PictureFn = Callable[[nn.Module, Batch, Path], None]


@dataclass
class Task:
    config: RunConfig
    model: nn.Module
    parameters: list[nn.Parameter]
    step: StepFn
    train_set: WindowDataset
    val_set: WindowDataset | None
    picture: PictureFn | None = None


@dataclass(frozen=True)
class Progress:
    """What the loop reports after each step; the CLI draws it."""

    step: int
    total: int
    epoch: int
    loss: float
    phase: str = "train"


ProgressFn = Callable[[Progress], None]


@dataclass
class Position:
    step: int = 0  # optimiser steps taken
    epoch: int = 0
    step_in_epoch: int = 0
    best_loss: float = math.inf
    last_eval_step: int = -1


@dataclass(frozen=True)
class FitResult:
    run_dir: Path
    steps: int
    epochs: int
    final_loss: float  # validation loss at the end (training loss where there is no validation split)
    best_loss: float


# ---- run folders -------------------------------------------------------------------------------------


def read_run_config(run_dir: Path, *, expect: Stage | None = None, flag: str = "--model") -> RunConfig:
    """The RunConfig of a run folder; RunError if it is no run, or a run of another stage."""
    path = run_dir / CONFIG_FILE
    if not path.is_file():
        made_by = f"`karnet train {expect}`" if expect is not None else "`karnet train`"
        raise RunError(
            f"{run_dir}: not a run folder (no {CONFIG_FILE}); pass to {flag} the --out of {made_by}"
        )
    try:
        data = json.loads(path.read_text())
        config = from_dict(RunConfig, data["config"], where=str(path))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, KarnetError) as err:
        raise RunError(f"{path}: unreadable run config ({err}); train the run again") from None
    if expect is not None and config.stage is not expect:
        raise RunError(
            f"{run_dir} holds a `{config.stage}` run, but {flag} needs the --out of `karnet train {expect}`"
        )
    return config


def load_checkpoint(run_dir: Path, which: str = BEST_CHECKPOINT) -> dict[str, Any]:
    """A checkpoint of a run (best.pt, falling back to last.pt), loaded with weights_only=True."""
    for name in (which, LAST_CHECKPOINT):
        path = run_dir / name
        if path.is_file():
            checkpoint: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=True)
            return checkpoint
    raise RunError(
        f"{run_dir}: no checkpoint ({which} or {LAST_CHECKPOINT}); train or --resume the run first"
    )


def load_weights(model: nn.Module, checkpoint: dict[str, Any], source: Path) -> None:
    """Load a checkpoint's weights, as a RunError (not a long traceback) when the shapes differ."""
    try:
        model.load_state_dict(checkpoint["model"])
    except RuntimeError as err:
        first = str(err).splitlines()[1].strip() if len(str(err).splitlines()) > 1 else str(err)
        raise RunError(f"{source}: checkpoint does not fit this model ({first}); train it again") from None


def _config_differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out: list[str] = []
        for key in sorted(set(old) | set(new)):
            out += _config_differences(old.get(key), new.get(key), f"{prefix}{key}.")
        return out
    return [] if old == new else [f"{prefix[:-1]} = {old!r} (asked {new!r})"]


def _identity(config: RunConfig) -> dict[str, Any]:
    """What a resumed run must share with its start: all but where the data and parents were found."""
    data: dict[str, Any] = to_dict(config)
    data["data"].pop("path")
    data.pop("parents")
    return data


def _prepare_run_dir(run_dir: Path, config: RunConfig, resume: bool) -> None:
    """Check a run to resume against `config`, or create a fresh run folder and its config.json."""
    if resume:
        if not (run_dir / CONFIG_FILE).is_file():
            raise RunError(f"{run_dir}: nothing to resume (no {CONFIG_FILE}); run without --resume")
        stored = read_run_config(run_dir, expect=config.stage, flag="--out")
        differences = _config_differences(_identity(stored), _identity(config))
        if differences:
            raise RunError(
                f"{run_dir}: cannot resume, the run was started with {'; '.join(differences)}; "
                "resume with the same options (or leave them out), or train into a new --out"
            )
        return  # without last.pt (stopped before its first checkpoint) it starts again from step 0
    if (run_dir / CONFIG_FILE).exists():
        raise RunError(f"{run_dir} already holds a run; pass --resume to continue it, or choose a new --out")
    run_dir.mkdir(parents=True, exist_ok=True)
    record = {
        "stage": str(config.stage),
        "config": to_dict(config),
        "dataset": {
            "path": config.data.path,
            "version_id": config.data.version_id,
            "recipe_id": config.data.recipe_id,
        },
        "parents": dict(config.parents),
    }
    (run_dir / CONFIG_FILE).write_text(canonical_json(record))


def _save_checkpoint(
    path: Path, task: Task, optimizer: torch.optim.Optimizer, scheduler: LRScheduler, pos: Position
) -> None:
    rng: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        rng["cuda"] = torch.cuda.get_rng_state_all()
    checkpoint = {
        "format": CHECKPOINT_FORMAT,
        "stage": str(task.config.stage),
        "model": task.model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "position": dataclasses.asdict(pos),
        "rng": rng,
        "config": to_dict(task.config),
    }
    tmp = path.with_suffix(".pt.tmp")
    torch.save(checkpoint, tmp)
    os.replace(tmp, path)  # a stop mid-write never leaves a broken checkpoint


def _restore(task: Task, optimizer: torch.optim.Optimizer, scheduler: LRScheduler, run_dir: Path) -> Position:
    checkpoint = torch.load(run_dir / LAST_CHECKPOINT, map_location="cpu", weights_only=True)
    load_weights(task.model, checkpoint, run_dir / LAST_CHECKPOINT)
    optimizer.load_state_dict(checkpoint["optimizer"])
    scheduler.load_state_dict(checkpoint["scheduler"])
    torch.set_rng_state(checkpoint["rng"]["torch"])
    if "cuda" in checkpoint["rng"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(checkpoint["rng"]["cuda"])
    return Position(**checkpoint["position"])


class MetricsLog:
    """metrics.csv, appended row by row; on resume, the rows logged after the checkpoint are dropped."""

    def __init__(self, path: Path, resumed_at: Position | None) -> None:
        self.path = path
        self.rows = []
        if resumed_at is not None:
            last = {"train": resumed_at.step, "val": resumed_at.last_eval_step}
            self.rows = [r for r in self.read() if int(r["step"]) <= last[r["phase"]]]
        with path.open("w", newline="") as f:
            writer = csv.DictWriter(f, METRICS_COLUMNS)
            writer.writeheader()
            writer.writerows(self.rows)

    def read(self) -> list[dict[str, str]]:
        if not self.path.is_file():
            return []
        with self.path.open(newline="") as f:
            return list(csv.DictReader(f))

    def append(self, **row: object) -> None:
        text = {k: ("" if row.get(k) is None else str(row[k])) for k in METRICS_COLUMNS}
        self.rows.append(text)
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, METRICS_COLUMNS).writerow(text)


# ---- the loop ------------------------------------------------------------------------------------------


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: no CUDA device here; use --device cpu or auto")
    if device not in ("cpu",) and not device.startswith("cuda"):
        raise ConfigError(f"--device {device!r}: use auto, cpu or cuda")
    return torch.device(device)


def deterministic(seed: int) -> None:
    """Seeded and, where PyTorch has them, deterministic kernels (CUDA needs the cuBLAS workspace)."""
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.backends.cudnn.benchmark = False


def loader(
    dataset: WindowDataset, batches: WindowBatches, workers: int, device: torch.device
) -> DataLoader[Batch]:
    """Batches in the sampler's order; `workers` processes decode row groups in parallel."""
    return DataLoader(
        dataset,
        batch_sampler=batches,
        collate_fn=collate_windows,
        num_workers=workers,
        persistent_workers=workers > 0,
        pin_memory=device.type == "cuda",
    )


def train_one_epoch(
    task: Task,
    optimizer: torch.optim.Optimizer,
    scheduler: LRScheduler,
    batches: Iterable[Batch],
    pos: Position,
    *,
    total: int,
    metrics: MetricsLog,
    save: Callable[[], None],
    on_progress: ProgressFn | None,
) -> None:
    """Steps until the epoch's batches run out or `total` steps are done."""
    task.model.train()
    for batch in batches:
        result = task.step(task.model, batch)
        optimizer.zero_grad(set_to_none=True)
        result.loss.backward()  # type: ignore[no-untyped-call]
        optimizer.step()
        scheduler.step()
        pos.step += 1
        pos.step_in_epoch += 1
        loss = float(result.loss.detach())
        accuracy = None if result.correct is None else result.correct / result.count
        metrics.append(
            step=pos.step,
            epoch=pos.epoch,
            phase="train",
            loss=loss,
            accuracy=accuracy,
            lr=optimizer.param_groups[0]["lr"],
        )
        if on_progress is not None:
            on_progress(Progress(pos.step, total, pos.epoch, loss))
        if pos.step % task.config.train.checkpoint_every == 0:
            save()
        if pos.step >= total:
            break


@torch.no_grad()
def evaluate(model: nn.Module, step: StepFn, batches: Iterable[Batch]) -> dict[str, float]:
    """Mean loss (and accuracy, for the classifier) over every batch, model in eval mode."""
    model.eval()
    loss_sum, count = 0.0, 0
    correct: int | None = None
    for batch in batches:
        result = step(model, batch)
        loss_sum += float(result.loss) * result.count
        count += result.count
        if result.correct is not None:
            correct = (correct or 0) + result.correct
    out = {"loss": loss_sum / max(count, 1)}
    if correct is not None:
        out["accuracy"] = correct / max(count, 1)
    return out


def planned_steps(config: TrainConfig, steps_per_epoch: int) -> int:
    limits = [config.max_steps] if config.max_steps is not None else []
    if config.epochs is not None:
        limits.append(config.epochs * steps_per_epoch)
    return min(limits)


def fit(
    task: Task,
    run_dir: Path,
    *,
    device: torch.device,
    workers: int = 0,
    resume: bool = False,
    on_progress: ProgressFn | None = None,
) -> FitResult:
    """Train `task` into `run_dir` (or continue it from last.pt with resume=True)."""
    config = task.config.train
    task.train_set.require(config.batch_size, f"one training batch (--batch-size {config.batch_size})")
    _prepare_run_dir(run_dir, task.config, resume)
    deterministic(config.seed)
    task.model.to(device)
    train_batches = WindowBatches(
        task.train_set.groups(),
        config.batch_size,
        seed=config.seed,
        shuffle=True,
        bucket=config.bucket_row_groups,
    )
    total = planned_steps(config, len(train_batches))
    optimizer = torch.optim.Adam(task.parameters, lr=config.lr)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=total, eta_min=config.lr_final)
    restore = resume and (run_dir / LAST_CHECKPOINT).is_file()
    pos = _restore(task, optimizer, scheduler, run_dir) if restore else Position()
    metrics = MetricsLog(run_dir / METRICS_FILE, resumed_at=pos if restore else None)
    train_loader = loader(task.train_set, train_batches, workers, device)
    val_loader = None
    if task.val_set is not None and len(task.val_set) > 0:
        val_batches = WindowBatches(task.val_set.groups(), config.batch_size, seed=config.seed, shuffle=False)
        val_loader = loader(task.val_set, val_batches, workers, device)
    else:
        log.warning("%s: no validation windows; best.pt follows the training loss", task.config.data.path)

    def save_last() -> None:
        _save_checkpoint(run_dir / LAST_CHECKPOINT, task, optimizer, scheduler, pos)

    final_loss = math.nan
    steps_per_epoch = len(train_batches)
    started = time.perf_counter()
    while pos.step < total:
        train_batches.set_epoch(pos.epoch, start=pos.step_in_epoch)
        train_one_epoch(
            task,
            optimizer,
            scheduler,
            train_loader,
            pos,
            total=total,
            metrics=metrics,
            save=save_last,
            on_progress=on_progress,
        )
        epoch_done = pos.step_in_epoch >= steps_per_epoch
        if epoch_done or pos.step >= total:
            final_loss = _evaluate_and_keep(task, val_loader, pos, metrics, run_dir, optimizer, scheduler)
        if epoch_done:
            pos.epoch += 1
            pos.step_in_epoch = 0
        if epoch_done or pos.step >= total:
            save_last()
    if pos.last_eval_step != pos.step:  # stopped between the last step and its evaluation
        final_loss = _evaluate_and_keep(task, val_loader, pos, metrics, run_dir, optimizer, scheduler)
        save_last()
    _draw(task, metrics, run_dir)
    log.info("%s: %d steps in %.1f s", run_dir, pos.step, time.perf_counter() - started)
    return FitResult(run_dir, pos.step, pos.epoch, final_loss, pos.best_loss)


def _evaluate_and_keep(
    task: Task,
    val_loader: DataLoader[Batch] | None,
    pos: Position,
    metrics: MetricsLog,
    run_dir: Path,
    optimizer: torch.optim.Optimizer,
    scheduler: LRScheduler,
) -> float:
    """Validation loss (or the training loss since the last evaluation), and best.pt when it improved."""
    if val_loader is not None:
        result = evaluate(task.model, task.step, val_loader)
    else:  # the training steps since the last evaluation, read back so a resumed run agrees
        recent = [
            float(r["loss"])
            for r in metrics.rows
            if r["phase"] == "train" and int(r["step"]) > pos.last_eval_step
        ]
        result = {"loss": sum(recent) / len(recent) if recent else math.nan}
    metrics.append(
        step=pos.step,
        epoch=pos.epoch,
        phase="val",
        loss=result["loss"],
        accuracy=result.get("accuracy"),
        lr=optimizer.param_groups[0]["lr"],
    )
    pos.last_eval_step = pos.step
    if result["loss"] < pos.best_loss or not (run_dir / BEST_CHECKPOINT).exists():
        pos.best_loss = min(pos.best_loss, result["loss"])
        _save_checkpoint(run_dir / BEST_CHECKPOINT, task, optimizer, scheduler, pos)
    return result["loss"]


def _draw(task: Task, metrics: MetricsLog, run_dir: Path) -> None:
    """loss.png, and the stage's picture of six windows spread over the validation split."""
    from karnet_models import plots  # matplotlib only when a picture is drawn

    plots.loss_curves(metrics.rows, run_dir / LOSS_PICTURE, title=f"{task.config.stage} loss")
    if task.picture is not None:
        dataset = task.val_set if task.val_set is not None and len(task.val_set) else task.train_set
        picked = sorted({round(i * (len(dataset) - 1) / 5) for i in range(6)})  # six spread windows
        batch = {k: torch.stack([dataset[i][k] for i in picked]) for k in dataset[0]}
        task.model.eval()
        with torch.no_grad():
            task.picture(task.model, batch, run_dir / FRAMES_PICTURE)
