"""The one training loop every stage shares.

A stage is a `Task`: a model, the parameters to optimise, a step function `(model, batch) -> StepResult`
and the window datasets. `fit` runs `train_one_epoch` and `evaluate` (the torchvision-references split)
with Adam and a cosine schedule, and keeps the run folder (see `config` for its files).

The batch order is a function of (seed, epoch), and a checkpoint records how far into its epoch it was,
so a run stopped and resumed ends with the same weights as one that never stopped.

Validation runs at the end of every epoch, or every `eval_every` steps; best.pt keeps the best validation
score by the task's `select`: the lowest loss, or (classifiers) the highest balanced accuracy.

Under torchrun the same loop runs in every process (`distributed`): each takes its slice of the global
batch, DDP averages the gradients, and rank 0 alone writes the run folder.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, cast, runtime_checkable

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn
from torch.optim.lr_scheduler import LRScheduler
from torch.utils.data import DataLoader, Sampler
from torch.utils.data import Dataset as TorchDataset

from karnet_data.errors import ConfigError
from karnet_data.format.schema import NUM_CLASSES
from karnet_models.metrics import classification_metrics, confusion_matrix
from karnet_models.training import distributed
from karnet_models.training.config import (
    BEST_CHECKPOINT,
    FRAMES_PICTURE,
    LAST_CHECKPOINT,
    LOSS_PICTURE,
    METRICS_FILE,
    RunConfig,
    TrainConfig,
)
from karnet_models.training.finetune import check_init, load_init
from karnet_models.training.provenance import run_provenance
from karnet_models.training.run_folder import (
    MetricsLog,
    config_dict,
    identity,
    open_run,
    restore_checkpoint,
    save_checkpoint,
)
from karnet_models.training.tensorboard import Board, loss_name
from karnet_models.windows import Batch, WindowBatches, collate_windows

log = logging.getLogger(__name__)

# Fewer validation windows and one window moves a head's score by over 3 %: best.pt is picked by chance.
MIN_VALIDATION_WINDOWS = 32


@dataclass(frozen=True)
class StepResult:
    loss: Tensor  # scalar; differentiable in training
    count: int  # samples in the batch
    correct: int | None = None  # classifier only
    predicted: Tensor | None = None  # classifier only: (B,) predicted classes ...
    labels: Tensor | None = None  # ... and (B,) true ones, for balanced accuracy and macro F1


StepFn = Callable[[nn.Module, Batch], StepResult]
PictureFn = Callable[[nn.Module, Batch, Path], None]


class Samples(Protocol):
    """What the loop reads from a split: windows (`WindowDataset`) or precomputed features (`FeatureSet`)."""

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> Batch: ...

    def groups(self) -> npt.NDArray[np.int64]: ...

    def require(self, count: int, what: str) -> None: ...


@runtime_checkable
class Labelled(Protocol):
    """A head's samples (the classifier's, the waypoint network's): every window carries a class."""

    def label_counts(self) -> tuple[str, npt.NDArray[np.int64]]:
        """What the classes are ("classes", "commands") and the windows of each, every class counted."""
        ...


class Select(enum.StrEnum):
    """Which validation score best.pt keeps."""

    LOSS = "loss"  # the lowest
    BALANCED_ACCURACY = "balanced_accuracy"  # the highest


@dataclass
class Task:
    config: RunConfig
    model: nn.Module
    parameters: list[nn.Parameter]
    step: StepFn
    train_set: Samples
    val_set: Samples | None
    picture: PictureFn | None = None
    select: Select = Select.LOSS
    unused: bool = False  # some trained parameters may miss a step (a branch whose command is absent)
    # validate before the first step, so that the start competes for best.pt: a model that starts as a
    # trained one (a waypoint head's state branch) then never ends worse on validation than its start
    validate_start: bool = False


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
    best_score: float = -math.inf  # balanced accuracy of best.pt where the task selects by it
    best_step: int = 0  # the step best.pt holds
    best_confusion: list[int] | None = None  # classifiers: best.pt's validation confusion, row-major


@dataclass(frozen=True)
class FitResult:
    run_dir: Path
    steps: int
    epochs: int
    final_loss: float  # validation loss at the end (training loss where there is no validation split)
    best_loss: float
    best_score: float | None = None  # validation balanced accuracy of best.pt (classifiers)
    already_finished: bool = False  # a resumed run that had done its planned steps: nothing trained
    warnings: tuple[str, ...] = ()  # why best.pt may say little (`split_warnings`), for the summary


def resolve_device(device: str) -> torch.device:
    """The device of `--device`; under torchrun a CUDA one is this process's cuda:LOCAL_RANK."""
    if device == "auto":
        return distributed.local_device(torch.device("cuda" if torch.cuda.is_available() else "cpu"))
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: no CUDA device here; use --device cpu or auto")
    if device not in ("cpu",) and not device.startswith("cuda"):
        raise ConfigError(f"--device {device!r}: use auto, cpu or cuda")
    return distributed.local_device(torch.device(device))


def deterministic(seed: int) -> None:
    """Seeded and, where PyTorch has them, deterministic kernels (CUDA needs the cuBLAS workspace)."""
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.backends.cudnn.benchmark = False


def loader(
    dataset: Samples, batches: Sampler[list[int]], workers: int, device: torch.device
) -> DataLoader[Batch]:
    """Batches in the sampler's order; `workers` processes decode row groups in parallel."""
    return DataLoader(
        cast(TorchDataset[Batch], dataset), batch_sampler=batches, collate_fn=collate_windows,
        num_workers=workers, persistent_workers=workers > 0, pin_memory=device.type == "cuda",
    )  # fmt: skip


def train_one_epoch(
    task: Task,
    step: Callable[[Batch], StepResult],
    optimizer: torch.optim.Optimizer,
    scheduler: LRScheduler,
    batches: Iterable[Batch],
    pos: Position,
    *,
    total: int,
    stop: int,
    metrics: MetricsLog,
    save: Callable[[], None],
    on_progress: ProgressFn | None,
) -> None:
    """Steps until the epoch's batches run out or `stop` (<= `total`) steps are done; `step` is the task's
    step on this rank's slice of each batch (see `distributed.stepper`)."""
    task.model.train()
    for batch in batches:
        result = step(batch)
        optimizer.zero_grad(set_to_none=True)
        result.loss.backward()  # type: ignore[no-untyped-call]
        optimizer.step()
        scheduler.step()
        pos.step += 1
        pos.step_in_epoch += 1
        loss, accuracy = distributed.batch_scores(float(result.loss.detach()), result.count, result.correct)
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
        if pos.step >= stop:
            break


@torch.no_grad()
def evaluate(
    model: nn.Module, step: StepFn, batches: Iterable[Batch]
) -> tuple[dict[str, float], npt.NDArray[np.int64] | None]:
    """Mean loss over every batch, model in eval mode; for the classifier also accuracy, balanced
    accuracy and macro F1 over all the windows, and the (classes, classes) confusion matrix (None for
    the other stages). Under torchrun each rank reads its share of the batches (`distributed.Strided`)
    and the sums are added up, so every rank returns the same scores."""
    model.eval()
    # loss sum, windows, correct, batches with a `correct`, batches with predictions, confusion matrix
    totals = np.zeros(5 + NUM_CLASSES * NUM_CLASSES)
    for batch in batches:
        result = step(model, batch)
        totals[0] += float(result.loss) * result.count
        totals[1] += result.count
        if result.correct is not None:
            totals[2:4] += (result.correct, 1)
        if result.predicted is not None and result.labels is not None:
            matrix = confusion_matrix(result.labels.cpu().numpy(), result.predicted.cpu().numpy())
            totals[4:] += np.concatenate([[1], matrix.ravel()])
    totals = distributed.all_sum(totals)
    count = max(totals[1], 1.0)
    out = {"loss": float(totals[0] / count)}
    if totals[3]:
        out["accuracy"] = float(totals[2] / count)
    confusion: npt.NDArray[np.int64] | None = None
    if totals[4]:
        confusion = totals[5:].reshape(NUM_CLASSES, NUM_CLASSES).astype(np.int64)
        scores = classification_metrics(confusion)
        out |= {k: float(scores[k]) for k in ("accuracy", "balanced_accuracy", "macro_f1")}
    return out, confusion


def split_warnings(val: Samples | None, select: Select) -> list[str]:
    """Why a head's best.pt may say little: its validation split `val` holds fewer than two classes, or
    too few windows to select on by `select` (a split with none already warns in `fit`)."""
    if not isinstance(val, Labelled) or len(val) == 0:
        return []
    score = "best val balanced accuracy" if select is Select.BALANCED_ACCURACY else "best val loss"
    kind, counts = val.label_counts()
    present = int(np.count_nonzero(counts))
    out = []
    if present < 2:
        out.append(f"validation holds {present} of {len(counts)} {kind}: {score} says little")
    if len(val) < MIN_VALIDATION_WINDOWS:
        out.append(
            f"validation holds {len(val)} windows (fewer than {MIN_VALIDATION_WINDOWS}): {score} picks "
            "best.pt by chance; build a larger dataset"
        )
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
    """Train `task` into `run_dir` (or continue it from last.pt with resume=True); under torchrun in
    every process, rank 0 writing."""
    config = task.config.train
    place = distributed.init(device)
    distributed.agree({**identity(task.config), "resume": resume})
    distributed.check_batch(config.batch_size, place)
    task.train_set.require(config.batch_size, f"one training batch (--batch-size {config.batch_size})")
    if not (resume and (run_dir / LAST_CHECKPOINT).is_file()):
        check_init(task.config)  # a run that starts: its --init must agree before its folder is written
    warnings = split_warnings(task.val_set, task.select)
    for line in warnings if place.main else ():
        log.warning("%s: %s", run_dir, line)
    provenance = run_provenance(device, task.config.data.version_id, warnings)
    checkpoint, rows = distributed.from_main(lambda: open_run(run_dir, task.config, resume, provenance))
    if checkpoint is None:
        load_init(task.model, task.config)  # --init: the weights it starts from (a resume keeps last.pt)
    deterministic(config.seed)
    task.model = distributed.sync_batchnorm(task.model.to(device), device, place)
    train_batches = WindowBatches(
        task.train_set.groups(),
        config.batch_size,
        seed=config.seed,
        shuffle=True,
        bucket=config.bucket_row_groups,
    )
    total = planned_steps(config, len(train_batches))
    optimizer = torch.optim.Adam(task.parameters, lr=config.lr, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=total, eta_min=config.lr_final)
    pos = Position()
    if checkpoint is not None:
        pos = Position(**restore_checkpoint(task.model, optimizer, scheduler, checkpoint, run_dir))
    step = distributed.stepper(task.model, task.step, device, place, unused=task.unused)
    board = Board(run_dir, fresh=True, loss=loss_name(task.config)) if place.main else None  # RUN/tb/
    on_progress = on_progress if place.main else None
    try:
        metrics = MetricsLog(run_dir / METRICS_FILE, rows, board, write=place.main)
        train_loader = loader(task.train_set, distributed.Shard(train_batches, place), workers, device)
        val_loader = None
        if task.val_set is not None and len(task.val_set) > 0:
            val_batches = WindowBatches(
                task.val_set.groups(), config.batch_size, seed=config.seed, shuffle=False
            )
            val_loader = loader(task.val_set, distributed.Strided(val_batches, place), workers, device)
        else:
            log.warning("%s: no validation windows; best.pt follows the training loss", task.config.data.path)

        def save_last() -> None:
            _keep(run_dir / LAST_CHECKPOINT, task, optimizer, scheduler, pos)

        def validate() -> float:
            return _evaluate_and_keep(task, val_loader, pos, metrics, run_dir, optimizer, scheduler)

        final_loss = _recorded_final_loss(metrics.rows)  # what a finished run, resumed, reports
        finished = checkpoint is not None and pos.step >= total
        steps_per_epoch = len(train_batches)
        every = config.eval_every
        started = time.perf_counter()
        if task.validate_start and checkpoint is None and val_loader is not None:
            final_loss = validate()  # step 0
        while pos.step < total:
            train_batches.set_epoch(pos.epoch, start=pos.step_in_epoch)
            stop = total if every is None else min(total, (pos.step // every + 1) * every)
            train_one_epoch(
                task, step, optimizer, scheduler, train_loader, pos, total=total, stop=stop, metrics=metrics,
                save=save_last, on_progress=on_progress,
            )  # fmt: skip
            epoch_done = pos.step_in_epoch >= steps_per_epoch
            due = pos.step >= total or (epoch_done if every is None else pos.step % every == 0)
            if due:
                final_loss = validate()
            if epoch_done:
                pos.epoch += 1
                pos.step_in_epoch = 0
            if epoch_done or due:
                save_last()
        if pos.last_eval_step != pos.step:  # stopped between the last step and its evaluation
            final_loss = validate()
            save_last()
        if place.main:
            _draw(task, metrics, run_dir, pos.step)
        log.info("%s: %d steps in %.1f s", run_dir, pos.step, time.perf_counter() - started)
        best_score = pos.best_score if task.select is Select.BALANCED_ACCURACY and val_loader else None
        if board is not None:
            _summarise(board, task, pos, final_loss, best_score)
        return FitResult(
            run_dir, pos.step, pos.epoch, final_loss, pos.best_loss, best_score, finished, tuple(warnings)
        )
    finally:
        if board is not None:
            board.close()


def _recorded_final_loss(rows: list[dict[str, str]]) -> float:
    """The loss of the last evaluation in metrics.csv (NaN before any)."""
    losses = [float(r["loss"]) for r in rows if r["phase"] == "val" and r["loss"]]
    return losses[-1] if losses else math.nan


def _evaluate_and_keep(
    task: Task,
    val_loader: DataLoader[Batch] | None,
    pos: Position,
    metrics: MetricsLog,
    run_dir: Path,
    optimizer: torch.optim.Optimizer,
    scheduler: LRScheduler,
) -> float:
    """Validation loss (or the training loss since the last evaluation), and best.pt when the task's
    score improved (the loss where there is no validation split)."""
    first = distributed.from_main(lambda: not (run_dir / BEST_CHECKPOINT).exists())  # as rank 0 sees it
    matrix = None
    if val_loader is not None:
        result, matrix = evaluate(task.model, task.step, val_loader)
    else:  # the training steps since the last evaluation, read back so a resumed run agrees
        since = [r for r in metrics.rows if r["phase"] == "train" and int(r["step"]) > pos.last_eval_step]
        recent = [float(r["loss"]) for r in since]
        result = {"loss": sum(recent) / len(recent) if recent else math.nan}
    metrics.append(
        step=pos.step,
        epoch=pos.epoch,
        phase="val",
        loss=result["loss"],
        accuracy=result.get("accuracy"),
        balanced_accuracy=result.get("balanced_accuracy"),
        macro_f1=result.get("macro_f1"),
        lr=optimizer.param_groups[0]["lr"],
    )
    pos.last_eval_step = pos.step
    if task.select is Select.BALANCED_ACCURACY and "balanced_accuracy" in result:
        better = result["balanced_accuracy"] > pos.best_score  # ties keep the earlier, less trained one
    else:
        better = result["loss"] < pos.best_loss
    pos.best_loss = min(pos.best_loss, result["loss"])
    if better or first:
        pos.best_score = max(pos.best_score, result.get("balanced_accuracy", -math.inf))
        pos.best_step = pos.step
        pos.best_confusion = None if matrix is None else [int(n) for n in matrix.ravel()]
        _keep(run_dir / BEST_CHECKPOINT, task, optimizer, scheduler, pos)
    return result["loss"]


def _summarise(board: Board, task: Task, pos: Position, final_loss: float, best_score: float | None) -> None:
    """The run's config and scores as hparams, and a classifier's best.pt confusion matrix, in its
    TensorBoard events (rank 0, at the end of the run; a resumed run writes them again)."""
    loss = board.loss
    scores = {
        f"final_{loss}": final_loss,
        f"best_{loss}": pos.best_loss,
        "best_balanced_accuracy": best_score,
    }
    board.summary(config_dict(task.config), scores, pos.step)
    if pos.best_confusion is not None:
        matrix = np.array(pos.best_confusion, dtype=np.int64).reshape(NUM_CLASSES, NUM_CLASSES)
        board.confusion(matrix, pos.best_step, title=f"validation, best.pt (step {pos.best_step})")


def _keep(
    path: Path, task: Task, optimizer: torch.optim.Optimizer, scheduler: LRScheduler, pos: Position
) -> None:
    if distributed.is_main():  # the other ranks hold the same weights
        save_checkpoint(path, task.config, task.model, optimizer, scheduler, dataclasses.asdict(pos))


def _draw(task: Task, metrics: MetricsLog, run_dir: Path, step: int) -> None:
    """loss.png, and the stage's picture of six windows spread over the validation split (also an
    image in the TensorBoard events, at the last step)."""
    from karnet_models import plots  # matplotlib only when a picture is drawn

    plots.loss_curves(metrics.rows, run_dir / LOSS_PICTURE, title=f"{task.config.stage} loss")
    if task.picture is not None:
        dataset = task.val_set if task.val_set is not None and len(task.val_set) else task.train_set
        picked = sorted({round(i * (len(dataset) - 1) / 5) for i in range(6)})  # six spread windows
        batch = {k: torch.stack([dataset[i][k] for i in picked]) for k in dataset[0]}
        task.model.eval()
        with torch.no_grad():
            task.picture(task.model, batch, run_dir / FRAMES_PICTURE)
        if metrics.board is not None:
            metrics.board.picture(run_dir / FRAMES_PICTURE, step)
