"""TensorBoard events of a run: the metrics.csv rows as scalars, the pictures as images, optional."""

from __future__ import annotations

import csv
import dataclasses
import logging
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from karnet_models.autoencoder import AutoencoderConfig
from karnet_models.losses import Loss
from karnet_models.training.config import TrainConfig
from karnet_models.training.loop import Progress
from karnet_models.training.stages import Runtime, train_autoencoder
from karnet_models.training.tensorboard import TB_DIR, Board, add_picture

SMALL_AE = AutoencoderConfig(widths=(2, 4, 8))
CPU = Runtime(device="cpu")
CONFIG = TrainConfig(epochs=None, max_steps=7, batch_size=16, seed=3, loss=Loss.MSE, checkpoint_every=2)


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.karnet_models.tiny_dataset import write_tiny_dataset

    return write_tiny_dataset(tmp_path_factory.mktemp("small") / "dataset", image_size=32)


def _events(run: Path) -> EventAccumulator:
    events = EventAccumulator(str(run / TB_DIR), size_guidance={"scalars": 0, "images": 0})
    events.Reload()
    return events


def _scalars(events: EventAccumulator, tag: str) -> list[tuple[int, float]]:
    return [(e.step, e.value) for e in events.Scalars(tag)]


def _csv(run: Path, phase: str, key: str) -> list[tuple[int, float]]:
    with (run / "metrics.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == phase and r[key]]
    return [(int(r["step"]), float(np.float32(r[key]))) for r in rows]  # events hold float32


def test_a_tiny_run_writes_events_whose_loss_scalars_equal_metrics_csv(
    small_dataset: Path, tmp_path: Path
) -> None:
    run = tmp_path / "ae"
    train_autoencoder(small_dataset, run, train=CONFIG, model=SMALL_AE, runtime=CPU)
    events = _events(run)
    assert list((run / TB_DIR).glob("events.out.tfevents.*"))
    assert _scalars(events, "train/loss") == _csv(run, "train", "loss")
    assert [s for s, _ in _scalars(events, "train/loss")] == list(range(1, 8))
    assert _scalars(events, "val/loss") == _csv(run, "val", "loss")
    assert _scalars(events, "lr") == _csv(run, "train", "lr")
    (frames,) = events.Images("frames")  # frames.png, at the last step
    assert frames.step == 7
    drawn = cv2.imread(str(run / "frames.png"))
    assert drawn is not None and (frames.height, frames.width) == drawn.shape[:2]


def test_a_resumed_run_has_events_without_the_steps_it_dropped(small_dataset: Path, tmp_path: Path) -> None:
    run = tmp_path / "ae"

    def stop_at_5(event: Progress) -> None:
        if event.step == 5:  # last.pt is at step 4: step 5 is logged, then dropped on resume
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_autoencoder(
            small_dataset, run, train=CONFIG, model=SMALL_AE, runtime=CPU, on_progress=stop_at_5
        )
    train_autoencoder(small_dataset, run, train=CONFIG, model=SMALL_AE, runtime=CPU, resume=True)
    events = _events(run)
    assert [s for s, _ in _scalars(events, "train/loss")] == list(range(1, 8))  # step 5 once
    assert _scalars(events, "train/loss") == _csv(run, "train", "loss")
    assert _scalars(events, "val/loss") == _csv(run, "val", "loss")


def test_without_tensorboard_a_run_trains_and_says_how_to_enable_it(
    small_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # its import now raises ImportError
    run = tmp_path / "ae"
    with caplog.at_level(logging.INFO, logger="karnet_models.training.tensorboard"):
        train_autoencoder(
            small_dataset, run, train=dataclasses.replace(CONFIG, max_steps=2), model=SMALL_AE, runtime=CPU
        )
    hints = [r.getMessage() for r in caplog.records if "pip install karnet[tensorboard]" in r.getMessage()]
    assert len(hints) == 1
    assert (run / "best.pt").is_file()
    assert not (run / TB_DIR).exists()


def test_classifier_scores_and_a_later_picture_reach_the_events(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    board = Board(run, fresh=True)
    row = {"step": "3", "phase": "val", "loss": "0.5", "accuracy": "0.75", "balanced_accuracy": "0.625",
           "macro_f1": "", "lr": "0.001"}  # fmt: skip
    board.row(row)
    board.close()
    picture = tmp_path / "waypoints.png"
    cv2.imwrite(str(picture), np.full((20, 30, 3), 128, np.uint8))
    add_picture(run, picture, 3)  # as train_waypoints does after the loop
    events = _events(run)
    assert _scalars(events, "val/balanced_accuracy") == [(3, 0.625)]
    assert _scalars(events, "val/accuracy") == [(3, 0.75)]
    assert "val/macro_f1" not in events.Tags()["scalars"]  # an empty cell is no score
    assert "lr" not in events.Tags()["scalars"]  # evaluations repeat the training rate
    (image,) = events.Images("waypoints")
    assert (image.step, image.height, image.width) == (3, 20, 30)


def test_a_fresh_board_removes_only_earlier_event_files(tmp_path: Path) -> None:
    folder = tmp_path / TB_DIR
    folder.mkdir()
    (folder / "events.out.tfevents.1.old").write_bytes(b"")
    (folder / "notes.txt").write_text("mine")
    Board(tmp_path, fresh=True).close()
    names = sorted(p.name for p in folder.iterdir())
    assert "events.out.tfevents.1.old" not in names
    assert "notes.txt" in names
