"""TensorBoard event files of a run (RUN/tb/): the metrics.csv rows as scalars, and the run's pictures.

Optional: written whenever `torch.utils.tensorboard` imports (it needs the `tensorboard` package, the
`karnet[tensorboard]` extra); without it a run logs one line saying how to enable them, and trains the
same. metrics.csv stays the record: on resume the event files are written again from the rows it kept,
so the two always agree (`tensorboard --logdir runs/` then shows no steps a resumed run dropped).

Tags: `train/loss`, `train/accuracy`, `lr`, `val/loss`, `val/accuracy`, `val/balanced_accuracy`,
`val/macro_f1`, and one image per picture, named after its file (`frames`, `waypoints`).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

TB_DIR = "tb"
EVENTS_GLOB = "events.out.tfevents.*"
INSTALL_HINT = "pip install karnet[tensorboard]"
SCORES = ("loss", "accuracy", "balanced_accuracy", "macro_f1")  # metrics.csv columns, per phase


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

    def __init__(self, run_dir: Path, *, fresh: bool) -> None:
        """fresh: remove the event files of an earlier start (a resume writes them again from
        metrics.csv); False appends, as a picture drawn after the loop does."""
        self.folder = run_dir / TB_DIR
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
        if self.writer is None or not path.is_file():
            return
        import cv2  # an opencv dependency of karnet_data; reads the PNG as (H, W, 3) BGR

        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            log.warning("%s: not a readable picture; left out of the TensorBoard events", path)
            return
        rgb = np.ascontiguousarray(image[:, :, ::-1])  # (H, W, 3) uint8
        self.writer.add_image(path.stem, rgb, step, dataformats="HWC")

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
