"""The world model at horizons: the predicted change, open-loop rollouts, the baselines, the training step."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from karnet_data.format.dataset import open_dataset
from karnet_models.autoencoder import AutoencoderConfig, Latent
from karnet_models.karnet import Fusion, KARNet, KARNetConfig, Predict
from karnet_models.losses import Loss
from karnet_models.training.config import TrainConfig
from karnet_models.training.run_folder import config_from_dict
from karnet_models.training.stages import karnet_step
from karnet_models.windows import Normaliser, StateForm
from karnet_models.world_model import DETAIL_WEIGHTS, HeadingUpCamera, horizon_scores, to_frames
from tests.karnet_models.tiny_dataset import EpisodeSpec

SMALL_AE = AutoencoderConfig(image_size=32, widths=(4, 8, 8), latent=Latent.SPATIAL)


def _karnet(predict: Predict = Predict.CHANGE, fusion: Fusion = Fusion.EARLY) -> KARNet:
    torch.manual_seed(0)
    return KARNet(KARNetConfig(autoencoder=SMALL_AE, fusion=fusion, predict=predict)).eval()


def test_a_fresh_change_model_predicts_that_nothing_changes_open_loop_too() -> None:
    net = _karnet()
    latents, states = torch.randn(2, 6, net.config.autoencoder.latent_dim), torch.randn(2, 6, 4)
    predicted = net.rollout(latents, states, states, context=3)
    torch.testing.assert_close(predicted[:, :3], latents[:, :3])  # teacher forced: each latent copied
    torch.testing.assert_close(predicted[:, 3:], latents[:, 2:3].expand(-1, 3, -1))  # open loop: the last


def test_the_absolute_form_is_the_papers_and_open_loop_feeds_back_its_predictions() -> None:
    net = _karnet(Predict.ABSOLUTE)
    latents, states = torch.randn(2, 5, net.config.autoencoder.latent_dim), torch.randn(2, 5, 4)
    closed = net.rollout(latents, states, states, context=5)
    torch.testing.assert_close(closed, net.predict_latents(latents, states, states))
    opened = net.rollout(latents, states, states, context=2)
    torch.testing.assert_close(opened[:, :2], closed[:, :2])  # the same until the loop opens
    fed = latents.clone()
    fed[:, 2:] = opened[:, 1:4]  # what open loop means: step t reads the prediction made at t-1
    torch.testing.assert_close(net.predict_latents(fed, states, states)[:, 2], opened[:, 2])


def test_a_recorded_karnet_without_a_predict_form_reads_as_the_papers() -> None:
    from karnet_data.config import to_dict

    recorded = to_dict(KARNetConfig(autoencoder=SMALL_AE))
    del recorded["predict"]
    config = {
        "stage": "karnet",
        "train": to_dict(TrainConfig()),
        "data": {"path": "d", "version_id": "v", "recipe_id": "r", "normaliser": {"mean": [0.0] * 8, "std": [1.0] * 8, "state": "paper"}},
        "autoencoder": None, "karnet": recorded, "classifier": None, "waypoints": None, "parents": {},
    }  # fmt: skip
    assert config_from_dict(config, "config.json").model_of(KARNetConfig).predict is Predict.ABSOLUTE


def test_the_ego_warp_shifts_and_turns_the_picture_about_the_car() -> None:
    camera = HeadingUpCamera(px_per_m=2.0, ego_px=(32.0, 56.0))
    north = np.pi / 2
    forward = camera.matrix(np.array([0.0, 0.0, north]), np.array([0.0, 2.0, north]))
    np.testing.assert_allclose(forward, [[1, 0, 0], [0, 1, 4]], atol=1e-12)  # 2 m ahead: the world 4 px down
    turned = camera.matrix(np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.1]))
    assert turned[0, 1] == pytest.approx(-np.sin(0.1)) and turned[1, 0] == pytest.approx(np.sin(0.1))
    ego = np.array([32.0, 56.0, 1.0])
    np.testing.assert_allclose(turned @ ego, [32.0, 56.0])  # it turns about the car itself


def test_horizons_in_seconds_follow_the_camera_rate() -> None:
    assert to_frames((0.05, 0.5, 1.0), 20.0) == (1, 10, 20)
    assert to_frames((0.05, 0.5, 1.0), 10.0) == (1, 5, 10)


def test_a_fresh_change_model_scores_exactly_the_latent_copy_at_every_horizon(
    make_dataset: Callable[..., Path],
) -> None:
    episodes = (EpisodeSpec("ep-000", (("train", 20),)), EpisodeSpec("ep-001", (("test", 20),)))
    ds = open_dataset(make_dataset(episodes=episodes, image_size=32))
    net = _karnet(fusion=Fusion.NONE)
    scores = horizon_scores(
        net, ds, "test", normaliser=Normaliser.from_dataset(ds, StateForm.PAPER), horizons=(1, 3)
    )
    assert scores.model.shape == (20 - 4 - 3 + 1, 2)
    np.testing.assert_allclose(scores.model, scores.baselines["latent_copy"], atol=1e-6)
    assert set(scores.baselines) == {"copy_last", "latent_copy", "ae_ceiling"}  # no heading-up geometry here
    assert (scores.baselines["copy_last"] <= 1.0 + 1e-9).all()
    summary = scores.summary()
    assert summary["horizons"] == [1, 3] and summary["horizons_s"] == pytest.approx([0.05, 0.15], rel=1e-3)


def test_the_last_frame_s_detail_carried_whole_turns_a_fresh_change_model_into_copy_last(
    make_dataset: Callable[..., Path],
) -> None:
    """A fresh change model decodes the last frame's latent; adding w = 1 of that frame's reconstruction
    error gives the last frame itself, and w = 0 the decoded prediction: the detail readout's two ends."""
    episodes = (EpisodeSpec("ep-000", (("train", 20),)), EpisodeSpec("ep-001", (("test", 20),)))
    ds = open_dataset(make_dataset(episodes=episodes, image_size=32))
    scores = horizon_scores(
        _karnet(fusion=Fusion.NONE), ds, "test", normaliser=Normaliser.from_dataset(ds, StateForm.PAPER),
        horizons=(1, 3),
    )  # fmt: skip
    assert scores.detail.shape == (*scores.model.shape, len(DETAIL_WEIGHTS))
    np.testing.assert_allclose(scores.with_detail((0.0, 0.0)), scores.model, atol=1e-6)
    np.testing.assert_allclose(scores.with_detail((1.0, 1.0)), scores.baselines["copy_last"], atol=1e-5)
    fitted = scores.with_detail(scores.detail_weights()).mean(axis=0)
    np.testing.assert_allclose(fitted, scores.detail.mean(axis=0).max(axis=1))  # the best weight a horizon
    summary = scores.summary((1.0, 0.0))
    assert summary["detail"]["weights"] == [1.0, 0.0]
    assert summary["detail"]["horizon_3"]["msssim_mean"] == pytest.approx(float(scores.model[:, 1].mean()))
    with pytest.raises(ValueError, match="2 horizons"):
        scores.with_detail((1.0,))


def test_the_training_step_rolls_out_and_a_frozen_autoencoder_does_not_move() -> None:
    net = _karnet()
    with torch.no_grad():  # BatchNorm statistics of pictures, as a pre-trained autoencoder has them
        net.autoencoder.train()
        for _ in range(30):
            net.autoencoder(torch.rand(8, 1, 32, 32))
    net.frozen_autoencoder = True
    net.autoencoder.requires_grad_(False)
    net.train()
    assert not net.autoencoder.training  # its BatchNorm keeps the pre-trained statistics
    config = TrainConfig(window=6, horizon=3, loss=Loss.MSE, freeze_autoencoder=True)
    batch = {
        "frames": torch.randint(0, 255, (2, 6, 1, 32, 32), dtype=torch.uint8),
        "state_c": torch.randn(2, 6, 4),
        "state_p": torch.randn(2, 6, 4),
    }
    before = {k: v.clone() for k, v in net.autoencoder.state_dict().items()}
    result = karnet_step(config)(net, batch)
    result.loss.backward()
    assert torch.isfinite(result.loss)
    assert all(p.grad is None for p in net.autoencoder.parameters())
    assert net.fc_out.weight.grad is not None and net.fc_out.weight.grad.abs().sum() > 0
    for k, v in net.autoencoder.state_dict().items():
        torch.testing.assert_close(v, before[k])


def test_a_horizon_leaves_context_or_is_refused() -> None:
    from karnet_data.errors import ConfigError

    with pytest.raises(ConfigError, match="--horizon 4 leaves no context frame"):
        TrainConfig(window=4, horizon=4)


def test_the_latent_loss_is_mse_to_the_encoders_latents_of_the_true_frames() -> None:
    from karnet_data.errors import ConfigError

    net = _karnet()
    net.frozen_autoencoder = True
    net.autoencoder.requires_grad_(False)
    net.eval()
    config = TrainConfig(window=5, horizon=2, freeze_autoencoder=True, latent_loss=True)
    frames = torch.randint(0, 255, (2, 5, 1, 32, 32), dtype=torch.uint8)
    states = torch.randn(2, 5, 4)
    loss = karnet_step(config)(net, {"frames": frames, "state_c": states, "state_p": states}).loss
    latents = net.encode(frames.float() / 255.0)
    # a fresh change model copies the latent: every step predicts its input, open loop the last true one
    copied = torch.cat([latents[:, :3], latents[:, 2:3]], dim=1)  # predictions of frames 2..5
    torch.testing.assert_close(loss, torch.nn.functional.mse_loss(copied, latents[:, 1:]))
    with pytest.raises(ConfigError, match="--latent-loss scores latents of a fixed encoder"):
        TrainConfig(latent_loss=True)


def test_the_relative_loss_is_one_for_the_latent_copy_at_every_horizon() -> None:
    """A fresh change model copies the latent it reads, so each step's MSE equals the copy's: 1 exactly;
    a prediction twice as far off as the copy at every step scores 4."""
    from karnet_data.errors import ConfigError
    from karnet_models.training.stages import latent_copy, relative_mse

    net = _karnet()
    net.frozen_autoencoder = True
    net.autoencoder.requires_grad_(False)
    net.eval()
    config = TrainConfig(window=6, horizon=3, freeze_autoencoder=True, latent_loss=True, relative_loss=True)
    frames = torch.randint(0, 255, (3, 6, 1, 32, 32), dtype=torch.uint8)
    states = torch.randn(3, 6, 4)
    loss = karnet_step(config)(net, {"frames": frames, "state_c": states, "state_p": states}).loss
    torch.testing.assert_close(loss, torch.tensor(1.0))
    latents = torch.randn(2, 5, 8)
    copy = latent_copy(latents, context=2)
    torch.testing.assert_close(copy[:, 2:], latents[:, 1:2].expand(-1, 3, -1))  # the last one read, held
    target = torch.randn(2, 5, 8)
    torch.testing.assert_close(relative_mse(target + 2 * (copy - target), target, copy), torch.tensor(4.0))
    with pytest.raises(ConfigError, match="--relative-loss divides the latents' MSE"):
        TrainConfig(freeze_autoencoder=True, relative_loss=True)
