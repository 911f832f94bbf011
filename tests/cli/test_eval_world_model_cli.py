"""`karnet eval-world-model`: a KARNet trained open loop, scored at horizons beside the baselines."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from karnet_cli.app import app
from tests.karnet_models.tiny_dataset import EpisodeSpec, write_tiny_dataset

runner = CliRunner()
COMMON = ["--max-steps", "1", "--batch-size", "2", "--device", "cpu", "--loss", "mse"]
EPISODES = (EpisodeSpec("ep-a", (("train", 10),)), EpisodeSpec("ep-b", (("train", 8), ("validation", 8))))


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> None:
    torch.set_num_threads(1)  # see tests/karnet_models/conftest.py


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("world")
    data = write_tiny_dataset(root / "dataset", EPISODES, image_size=32)
    ae = [
        "train",
        "ae",
        "--data",
        str(data),
        "--out",
        str(root / "ae"),
        "--image-size",
        "32",
        "--widths",
        "4,8,8",
    ]
    assert runner.invoke(app, [*ae, *COMMON]).exit_code == 0
    karnet = ["train", "karnet", "--data", str(data), "--out", str(root / "k"), "--ae", str(root / "ae")]
    rollout = ["--window", "4", "--horizon", "2", "--freeze-autoencoder", "--state", "ego"]
    result = runner.invoke(app, [*karnet, *rollout, *COMMON])
    assert result.exit_code == 0, result.output
    return data, root / "k"


def test_the_report_scores_each_horizon_against_the_baselines(run: tuple[Path, Path]) -> None:
    data, model = run
    args = ["eval-world-model", "--model", str(model), "--data", str(data), "--split", "validation"]
    result = runner.invoke(app, [*args, "--horizons", "1,2", "--context", "2", "--json", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["horizons"] == [1, 2]
    assert set(report["model"]) == {"horizon_1", "horizon_2"}
    assert {"copy_last", "latent_copy", "ae_ceiling"} <= set(report["baselines"])  # no warp: not highway
    assert 0.0 < report["model"]["horizon_1"]["msssim_mean"] <= 1.0
    assert json.loads((model / "world-model-validation.json").read_text()) == report
    assert (model / "world-model-validation.png").stat().st_size > 0
    table = runner.invoke(app, [*args, "--horizons-s", "0.05", "--context", "2", "--device", "cpu"])
    assert table.exit_code == 0, table.output
    assert "copy_last" in table.output and "1 ( 0.05 s)" in table.output  # 20 fps: one frame


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--horizons", "1,x"], "give numbers separated by commas"),
        (["--horizons", "1", "--horizons-s", "0.1"], "give --horizons or --horizons-s, not both"),
        (["--horizons", "0"], "every horizon must be > 0"),
    ],
)
def test_bad_horizons_are_one_line_errors(run: tuple[Path, Path], extra: list[str], message: str) -> None:
    data, model = run
    result = runner.invoke(app, ["eval-world-model", "--model", str(model), "--data", str(data), *extra])
    assert result.exit_code == 2
    assert message in result.output
