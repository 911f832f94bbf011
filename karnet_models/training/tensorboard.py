"""TensorBoard event files of a run (RUN/tb/): the metrics.csv rows as scalars, and the run's pictures.

Optional: written whenever `torch.utils.tensorboard` imports (it needs the `tensorboard` package, the
`tensorboard` extra); without it a run logs one line saying how to enable them, and trains the same.
metrics.csv stays the record: on resume the event files are written again from the rows it kept, so the
two always agree (`tensorboard --logdir runs/` then shows no steps a resumed run dropped).

Tags name what they measure, so the charts of several runs never put two units on one axis: the loss
column as `train/<loss>` and `val/<loss>` with `<loss>` one of `mse`, `msssim_loss` (1 - MS-SSIM),
`cross_entropy` (classifiers) and `l1` (waypoints), see `loss_name`; `train/accuracy`, `val/accuracy`,
`val/balanced_accuracy`, `val/macro_f1`, `lr`; one image per picture, named after its file (`frames`,
`waypoints`); at the end of a run its config flattened as hparams with its final and best scores
(`hparams/final_<loss>`, `hparams/best_<loss>`, `hparams/best_balanced_accuracy`), and for a classifier
the validation confusion matrix of best.pt as the image `val/confusion_matrix`.
"""

from __future__ import annotations

import json
import logging
import math
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from karnet_data.format.schema import CLASS_NAMES
from karnet_models.losses import Loss
from karnet_models.training.config import RunConfig, Stage

log = logging.getLogger(__name__)

TB_DIR = "tb"
EVENTS_GLOB = "events.out.tfevents.*"
INSTALL_HINT = 'pip install -e ".[tensorboard]"'  # or `pip install tensorboard`: the extra holds only it
LOSS_COLUMN = "loss"  # metrics.csv's loss, tagged by what it measures (`loss_name`)
SCORES = ("accuracy", "balanced_accuracy", "macro_f1")  # metrics.csv's other columns, per phase
HPARAMS_PREFIX = "hparams/"  # the scores of the hparams table: tags of their own, never a curve's
CONFUSION_TAG = "val/confusion_matrix"
HParam = bool | int | float | str


def loss_name(config: RunConfig) -> str:
    """What a run's loss column measures, as its tags name it: `mse`, `msssim_loss` (1 - MS-SSIM),
    `cross_entropy` (the classifier's, class-weighted or not), `l1` (waypoints and speed) or
    `relative_mse` (KARNet's latent MSE over the latent copy's, `--relative-loss`)."""
    if config.stage is Stage.CLASSIFIER:
        return "cross_entropy"
    if config.stage is Stage.WAYPOINTS:
        return "l1"
    if config.train.relative_loss:
        return "relative_mse"
    return "msssim_loss" if config.train.loss is Loss.MSSSIM else "mse"


def flat_hparams(config: Mapping[str, Any], prefix: str = "") -> dict[str, HParam]:
    """config.json's object as TensorBoard hparams: nested keys dotted (`train.lr`, `karnet.fusion`),
    lists as their JSON text (`autoencoder.widths`); nulls left out (hparams have none: an unset
    option, or the model keys of the other stages)."""
    flat: dict[str, HParam] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat |= flat_hparams(value, f"{name}.")
        elif isinstance(value, bool | int | float | str):
            flat[name] = value
        elif value is not None:
            flat[name] = json.dumps(value)
    return flat


def _writer_class() -> Any | None:
    """torch's SummaryWriter, or None when the tensorboard package is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # torch raises it itself when `tensorboard` is missing
        return None
    return SummaryWriter


def _number(value: object) -> float | None:
    """A metrics value as a float; None for an empty cell (a score this phase or stage lacks)."""
    if value is None or value == "":
        return None
    return float(str(value))


class Board:
    """A SummaryWriter into RUN/tb/, or a no-op where tensorboard is not installed."""

    def __init__(self, run_dir: Path, *, fresh: bool, loss: str = LOSS_COLUMN) -> None:
        """fresh: remove the event files of an earlier start (a resume writes them again from
        metrics.csv); False appends, as a picture drawn after the loop does. loss: the tag of the loss
        column, `loss_name(config)` (the default only for a board that adds pictures)."""
        self.folder = run_dir / TB_DIR
        self.loss = loss
        writer_class = _writer_class()
        self.writer: Any | None = None
        if writer_class is None:
            if fresh:  # once per run, not once per picture
                log.info("%s: no TensorBoard event files; enable them with `%s`", run_dir, INSTALL_HINT)
            return
        if fresh and self.folder.is_dir():
            for old in self.folder.glob(EVENTS_GLOB):  # only the files a writer made here
                old.unlink()
        self.writer = writer_class(log_dir=str(self.folder))

    @property
    def enabled(self) -> bool:
        return self.writer is not None

    def row(self, row: Mapping[str, object]) -> None:
        """One metrics.csv row (typed values or the csv's text) as scalars at its step."""
        if self.writer is None:
            return
        step, phase = int(str(row["step"])), str(row["phase"])
        loss = _number(row.get(LOSS_COLUMN))
        if loss is not None:
            self.writer.add_scalar(f"{phase}/{self.loss}", loss, step)
        for key in SCORES:
            value = _number(row.get(key))
            if value is not None:
                self.writer.add_scalar(f"{phase}/{key}", value, step)
        lr = _number(row.get("lr"))
        if phase == "train" and lr is not None:  # evaluations repeat the training step's rate
            self.writer.add_scalar("lr", lr, step)

    def rows(self, rows: Iterable[Mapping[str, object]]) -> None:
        for row in rows:
            self.row(row)

    def picture(self, path: Path, step: int) -> None:
        """A PNG the run drew (frames.png, waypoints.png) as the image `path.stem` at `step`."""
        self._png(path.stem, path, step)

    def summary(self, config: Mapping[str, Any], scores: Mapping[str, float | None], step: int) -> None:
        """The run's config (config.json's object, flattened) as hparams, with its `scores` (final and
        best; a missing or non-finite one left out) under `hparams/`, in the run's own event file: one
        row per run folder in the HParams dashboard of `tensorboard --logdir runs/`."""
        if self.writer is None:
            return
        from torch.utils.tensorboard.summary import hparams

        metrics = {
            f"{HPARAMS_PREFIX}{k}": float(v) for k, v in scores.items() if v is not None and math.isfinite(v)
        }
        # SummaryWriter.add_hparams would write them into a new run named by the clock; these three
        # summaries (experiment, session start and end) in this run's file do the same without it
        for record in hparams(flat_hparams(config), metrics):  # type: ignore[no-untyped-call]
            self.writer.file_writer.add_summary(record, step)
        for tag, value in metrics.items():
            self.writer.add_scalar(tag, value, step)

    def confusion(self, matrix: npt.NDArray[np.int64], step: int, *, title: str) -> None:
        """A (classes, classes) confusion matrix (rows true, columns predicted) as the image
        `val/confusion_matrix`, drawn as `eval-classifier` draws its confusion-<split>.png."""
        if self.writer is None:
            return
        from karnet_models import plots  # matplotlib only when a picture is drawn

        with tempfile.TemporaryDirectory() as scratch:
            path = Path(scratch) / "confusion.png"
            plots.confusion(matrix, CLASS_NAMES, path, title=title)
            self._png(CONFUSION_TAG, path, step)

    def _png(self, tag: str, path: Path, step: int) -> None:
        if self.writer is None or not path.is_file():
            return
        import cv2  # an opencv dependency of karnet_data; reads the PNG as (H, W, 3) BGR

        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            log.warning("%s: not a readable picture; left out of the TensorBoard events", path)
            return
        rgb = np.ascontiguousarray(image[:, :, ::-1])  # (H, W, 3) uint8
        self.writer.add_image(tag, rgb, step, dataformats="HWC")

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()  # flushes: the events are on disk when fit returns
            self.writer = None


def add_picture(run_dir: Path, path: Path, step: int) -> None:
    """Add a picture drawn after the loop closed its writer (a new event file in RUN/tb/)."""
    board = Board(run_dir, fresh=False)
    try:
        board.picture(path, step)
    finally:
        board.close()
