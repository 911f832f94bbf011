"""World-model quality next to the baselines that need no learning: the mean frame and copy-last."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from karnet_data.format.dataset import open_dataset
from karnet_models.autoencoder import Autoencoder, AutoencoderConfig
from karnet_models.errors import WindowError
from karnet_models.karnet import Fusion, KARNet, KARNetConfig
from karnet_models.losses import ms_ssim
from karnet_models.quality import autoencoder_quality, karnet_quality, mean_train_frame
from karnet_models.windows import Normaliser, StateForm, WindowDataset

SMALL = AutoencoderConfig(widths=(4, 8, 16))  # 32 px frames: 2 MS-SSIM scales


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.karnet_models.tiny_dataset import write_tiny_dataset

    return write_tiny_dataset(tmp_path_factory.mktemp("quality") / "dataset", image_size=64)


def _mean_drawer(config: AutoencoderConfig, mean: torch.Tensor) -> Autoencoder:
    """An autoencoder whose decoder adds nothing to its offset: it draws the mean frame."""
    model = Autoencoder(config)
    nn.init.zeros_(model.decoder[-1][0].weight)
    nn.init.zeros_(model.decoder[-1][0].bias)
    model.set_mean_frame(mean)
    return model


def test_the_mean_train_frame_is_the_mean_of_the_resized_train_frames(small_dataset: Path) -> None:
    dataset = open_dataset(small_dataset)
    frames = WindowDataset(
        dataset, "train", window=1, normaliser=Normaliser.from_dataset(dataset), image_size=32
    )
    expected = np.mean([frames[i]["frames"][0].numpy() / 255.0 for i in range(len(frames))], axis=0)
    np.testing.assert_allclose(mean_train_frame(dataset, 32).numpy(), expected, atol=1e-6)


def test_an_autoencoder_that_draws_the_mean_frame_scores_the_mean_frame(small_dataset: Path) -> None:
    mean = mean_train_frame(small_dataset, 32)
    # clamp(0.01, 0.99) of the offset is the only difference: none on these frames' mean
    assert float(mean.min()) > 0.01 and float(mean.max()) < 0.99
    quality = autoencoder_quality(_mean_drawer(SMALL, mean), small_dataset, "test")
    assert quality["msssim_mean"] == pytest.approx(quality["mean_frame_msssim"], abs=1e-5)
    assert quality["mse_mean"] == pytest.approx(quality["mean_frame_mse"], rel=1e-4)
    assert (quality["frames"], quality["scales"], quality["image_size"]) == (16, 2, 32)
    assert 0.0 < quality["mean_frame_msssim"] < 1.0


def test_karnet_quality_scores_predictions_copy_last_and_the_mean_on_the_same_frames(
    small_dataset: Path,
) -> None:
    torch.manual_seed(0)
    model = KARNet(KARNetConfig(autoencoder=SMALL, fusion=Fusion.EARLY, state=StateForm.EGO))
    quality = karnet_quality(model, small_dataset, "test", window=4, batch_size=5)
    dataset = open_dataset(small_dataset)
    windows = WindowDataset(dataset, "test", window=4, normaliser=Normaliser.from_dataset(dataset, StateForm.EGO),
                            image_size=32)  # fmt: skip
    frames = (
        torch.stack([windows[i]["frames"] for i in range(len(windows))]).float() / 255.0
    )  # (W, 4, 1, 32, 32)
    copy = ms_ssim(frames[:, :-1].flatten(0, 1), frames[:, 1:].flatten(0, 1))
    assert quality["copy_last_msssim"] == pytest.approx(float(copy), abs=1e-5)
    assert (quality["windows"], quality["frames"]) == (13, 39)  # 16 test frames -> 13 windows x 3 predictions
    assert set(quality) >= {"msssim_mean", "mean_frame_msssim", "last_step_msssim", "scales"}
    assert model.training  # left in the mode it came in
    with pytest.raises(WindowError, match="window 1: KARNet predicts the next frame"):
        karnet_quality(model, small_dataset, "test", window=1)
