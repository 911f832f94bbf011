"""`karnet train ae | karnet` options for smaller frames, other autoencoders and the ego state form."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from karnet_cli.app import app
from tests.karnet_models.tiny_dataset import EpisodeSpec, write_tiny_dataset

runner = CliRunner()
COMMON = ["--max-steps", "1", "--batch-size", "4", "--device", "cpu", "--loss", "mse"]
EPISODES = (EpisodeSpec("ep-a", (("train", 10),)), EpisodeSpec("ep-b", (("train", 8), ("validation", 6))))


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> None:
    torch.set_num_threads(1)  # see tests/karnet_models/conftest.py


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("wm") / "dataset", EPISODES, image_size=64)


def _config(run: Path) -> dict[str, object]:
    config: dict[str, object] = json.loads((run / "config.json").read_text())["config"]
    return config


def test_train_ae_at_a_smaller_size_with_given_widths_and_a_spatial_latent(
    data: Path, tmp_path: Path
) -> None:
    args = ["train", "ae", "--data", str(data), "--out", str(tmp_path / "ae"), *COMMON]
    result = runner.invoke(app, [*args, "--image-size", "32", "--widths", "4,8,16", "--latent", "spatial"])
    assert result.exit_code == 0, result.output
    ae = _config(tmp_path / "ae")["autoencoder"]
    assert ae == {"image_size": 32, "in_channels": 1, "latent": "spatial", "latent_dim": 128,
                  "mean_offset": True, "widths": [4, 8, 16]}  # fmt: skip
    assert "train ae (32 px, MSE)" in result.output  # the loss trained with (COMMON's --loss mse)
    again = runner.invoke(app, [*args, "--resume"])  # resumes the recorded model, not the paper's
    assert again.exit_code == 0, again.output
    result = runner.invoke(app, ["train", "karnet", "--data", str(data), "--out", str(tmp_path / "k"),
                                 "--ae", str(tmp_path / "ae"), "--state", "ego", *COMMON])  # fmt: skip
    assert result.exit_code == 0, result.output
    karnet = _config(tmp_path / "k")["karnet"]
    assert karnet["state"] == "ego" and karnet["autoencoder"]["image_size"] == 32  # type: ignore[index]


def test_image_size_alone_takes_the_paper_s_last_widths(data: Path, tmp_path: Path) -> None:
    args = ["train", "ae", "--data", str(data), "--out", str(tmp_path / "ae"), *COMMON, "--image-size", "64"]
    result = runner.invoke(app, [*args, "--no-mean-offset"])
    assert result.exit_code == 0, result.output
    ae = _config(tmp_path / "ae")["autoencoder"]
    assert ae["widths"] == [8, 16, 32, 64] and ae["mean_offset"] is False  # type: ignore[index]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--image-size", "64", "--widths", "16,32,64"], "64 px frames take 4 widths"),
        (["--widths", "16,x"], "--widths must be positive integers separated by commas"),
        (["--image-size", "128"], "frames are 64x64 with 1 channel.*smaller --image-size"),
    ],
)
def test_bad_world_model_options_are_one_line_errors(
    data: Path, tmp_path: Path, extra: list[str], message: str
) -> None:
    result = runner.invoke(
        app, ["train", "ae", "--data", str(data), "--out", str(tmp_path / "ae"), *COMMON, *extra]
    )
    assert result.exit_code == (2 if "16,x" in extra else 1)  # a malformed value is a usage error
    assert len(result.stderr.strip().splitlines()) == 1
    assert re.search(message, result.stderr), result.stderr
