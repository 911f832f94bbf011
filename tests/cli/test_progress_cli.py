"""Training never goes silent: a status line before the bar and after it, plain lines off a terminal."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from karnet_cli.app import app
from tests.karnet_models.tiny_dataset import EpisodeSpec, write_tiny_dataset

runner = CliRunner()
EPISODES = (EpisodeSpec("ep-a", (("train", 12),)), EpisodeSpec("ep-b", (("train", 8), ("validation", 6))))


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> None:
    torch.set_num_threads(1)  # see tests/karnet_models/conftest.py


def test_off_a_terminal_a_run_prints_its_phases_and_plain_progress_lines(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("karnet_cli.common.STATUS_AFTER_S", 0.0)  # every phase line, however short
    data = write_tiny_dataset(tmp_path / "dataset", EPISODES, image_size=32)
    args = ["train", "ae", "--data", str(data), "--out", str(tmp_path / "ae"), "--image-size", "32"]
    common = [
        "--widths",
        "4,8,8",
        "--max-steps",
        "20",
        "--batch-size",
        "2",
        "--loss",
        "mse",
        "--device",
        "cpu",
    ]
    result = runner.invoke(app, [*args, *common])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    name = "train ae (32 px, MSE)"
    assert lines[0] == f"{name}: opening the dataset and indexing its windows"
    counts = [
        line.split(": ", 1)[1].split()[0] for line in lines if line.startswith(f"{name}: ") and "/20" in line
    ]
    assert counts == [f"{n}/20" for n in range(2, 21, 2)]  # a line per tenth, never a cut-off bar
    assert f"{name}: validating, writing best.pt and pictures" in lines
    finishing = lines.index(f"{name}: validating, writing best.pt and pictures")
    assert all("/20" not in line for line in lines[finishing:])  # after the last step, before the summary
    assert "20 steps" in lines[-1]


def test_a_phase_that_ends_at_once_prints_no_status_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("karnet_cli.common.STATUS_AFTER_S", 2.0)  # the default (tests/conftest.py holds it)
    missing = tmp_path / "no-dataset"
    result = runner.invoke(app, ["train", "ae", "--data", str(missing), "--out", str(tmp_path / "ae")])
    assert result.exit_code == 1
    assert result.output.count("\n") == 1 and result.output.startswith("error: ")  # the error alone
