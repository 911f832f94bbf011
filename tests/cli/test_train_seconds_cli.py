"""`--window-s` / `--horizon-s`: spans of time made frames at the dataset's own camera rate."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_models.training.run_folder import read_run_config
from tests.karnet_models.tiny_dataset import EpisodeSpec, write_tiny_dataset

runner = CliRunner()
STEPS = ["--max-steps", "1", "--batch-size", "2", "--device", "cpu"]
EPISODES = (
    EpisodeSpec("ep-a", (("train", 16),)),
    EpisodeSpec("ep-b", (("train", 10), ("validation", 10))),
    EpisodeSpec("ep-c", (("test", 10),)),
)


@pytest.fixture(scope="module")
def data_10hz(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("seconds")
    data = write_tiny_dataset(root / "data", EPISODES, image_size=32, fps=10.0)
    args = ["train", "ae", "--data", str(data), "--out", str(root / "ae"), "--widths", "4,8,8", *STEPS]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    return data


def test_karnet_window_and_horizon_in_seconds_become_frames_at_10_hz(data_10hz: Path, tmp_path: Path) -> None:
    out = tmp_path / "k"
    args = [
        "train",
        "karnet",
        "--data",
        str(data_10hz),
        "--ae",
        str(data_10hz.parent / "ae"),
        "--out",
        str(out),
    ]
    result = runner.invoke(app, [*args, "--window-s", "0.6", "--horizon-s", "0.3", *STEPS])
    assert result.exit_code == 0, result.output
    train = read_run_config(out).train
    assert (train.window, train.horizon) == (6, 3)


def test_classifier_window_in_seconds(data_10hz: Path, tmp_path: Path) -> None:
    out = tmp_path / "c"
    args = [
        "train",
        "classifier",
        "--data",
        str(data_10hz),
        "--input",
        "ekf",
        "--out",
        str(out),
        "--window-s",
        "0.2",
    ]
    result = runner.invoke(app, [*args, *STEPS])
    assert result.exit_code == 0, result.output
    assert read_run_config(out).train.window == 2


def test_frames_and_seconds_together_are_refused(data_10hz: Path, tmp_path: Path) -> None:
    args = ["train", "classifier", "--data", str(data_10hz), "--input", "ekf", "--out", str(tmp_path / "c")]
    result = runner.invoke(app, [*args, "--window", "3", "--window-s", "0.2", *STEPS])
    assert result.exit_code == 2 and "give --window or --window-s, not both" in result.output
