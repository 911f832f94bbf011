"""The three models: shapes and parameter counts pinned to the paper's architecture."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

from karnet_data.errors import ConfigError
from karnet_models.autoencoder import Autoencoder, AutoencoderConfig, Latent, count_parameters
from karnet_models.classifier import ActionClassifier, ClassifierConfig, ClassifierInput, in_features
from karnet_models.karnet import Fusion, KARNet, KARNetConfig


def test_autoencoder_maps_1x256x256_to_a_128_latent_and_back() -> None:
    model = Autoencoder(AutoencoderConfig()).eval()
    with torch.no_grad():
        latent = model.encode(torch.rand(2, 1, 256, 256))
        decoded = model.decode(latent)
    assert latent.shape == (2, 128)
    assert decoded.shape == (2, 1, 256, 256)
    assert float(decoded.min()) >= 0.0 and float(decoded.max()) <= 1.0  # sigmoid output


def test_autoencoder_layers_follow_the_paper_table() -> None:
    model = Autoencoder(AutoencoderConfig())
    sides, x = [], torch.rand(2, 1, 256, 256)
    for block in model.encoder:
        x = block(x)
        sides.append(tuple(x.shape[1:]))
    # conv3-2 x2 -> 2x128x128 ... conv3-64 x2 -> 64x4x4, conv3-128 -> 128x1x1; stride 2 then 1 in a pair
    assert sides == [(2, 128, 128), (2, 128, 128), (4, 64, 64), (4, 64, 64), (8, 32, 32), (8, 32, 32),
                     (16, 16, 16), (16, 16, 16), (32, 8, 8), (32, 8, 8), (64, 4, 4), (64, 4, 4), (128, 1, 1)]  # fmt: skip
    convs = [m for m in model.modules() if isinstance(m, nn.Conv2d | nn.ConvTranspose2d)]
    assert all(m.kernel_size == (3, 3) for m in convs)
    assert [m.stride[0] for m in model.encoder.modules() if isinstance(m, nn.Conv2d)] == [2, 1] * 6 + [2]
    assert model.encoder[-1][0].padding == (0, 0)
    sides, x = [], torch.rand(2, 128, 1, 1)
    for block in model.decoder:
        x = block(x)
        sides.append(tuple(x.shape[1:]))
    assert sides[0] == (64, 4, 4) and sides[2::2] == [(32, 8, 8), (16, 16, 16), (8, 32, 32), (4, 64, 64),
                                                     (2, 128, 128), (1, 256, 256)]  # fmt: skip
    assert isinstance(model.decoder[-1][-1], nn.Sigmoid)
    batch_norms = sum(isinstance(m, nn.BatchNorm2d) for m in model.modules())
    assert batch_norms == len(convs) - 1  # every conv but the one feeding the sigmoid


def test_autoencoder_parameter_counts_are_pinned() -> None:
    model = Autoencoder(AutoencoderConfig())
    assert count_parameters(model.encoder) == 148_578
    assert count_parameters(model.decoder) == 148_195
    assert count_parameters(model) == 296_773


@pytest.mark.parametrize(("fusion", "parameters"), [("none", 428_869), ("early", 429_893), ("late", 429_893)])
def test_karnet_parameter_counts_per_fusion_mode(fusion: str, parameters: int) -> None:
    model = KARNet(KARNetConfig(fusion=Fusion(fusion)))
    assert count_parameters(model) == parameters
    assert count_parameters(model) - count_parameters(model.autoencoder) == parameters - 296_773


def _small_karnet(fusion: Fusion) -> KARNet:
    """A small KARNet as training leaves it: the change layer moved from its zero start."""
    torch.manual_seed(0)
    model = KARNet(KARNetConfig(autoencoder=AutoencoderConfig(widths=(2, 4)), fusion=fusion)).eval()
    torch.nn.init.normal_(model.fc_out.weight, std=0.1)
    return model


@pytest.mark.parametrize("fusion", list(Fusion))
def test_karnet_predicts_frames_2_to_t_from_frames_1_to_t_minus_1(fusion: Fusion) -> None:
    model = _small_karnet(fusion)
    frames, states = torch.rand(3, 4, 1, 16, 16), torch.randn(3, 4, 4)
    latents, predicted = model(frames, states, states)
    assert latents.shape == predicted.shape == (3, 4, 128)  # (B, T, L)
    assert model.predict_frames(frames, states, states).shape == (3, 3, 1, 16, 16)


@pytest.mark.parametrize(
    ("fusion", "uses_corrected", "uses_predicted"),
    [(Fusion.NONE, False, False), (Fusion.EARLY, True, True), (Fusion.LATE, True, True)],
)
def test_fusion_mode_decides_which_ekf_states_reach_the_prediction(
    fusion: Fusion, uses_corrected: bool, uses_predicted: bool
) -> None:
    model = _small_karnet(fusion)
    latents, s_c, s_p = torch.randn(2, 4, 128), torch.randn(2, 4, 4), torch.randn(2, 4, 4)
    with torch.no_grad():
        base = model.predict_latents(latents, s_c, s_p)
        moved_c = model.predict_latents(latents, s_c + 1.0, s_p)
        moved_p = model.predict_latents(latents, s_c, s_p + 1.0)
    assert (not torch.equal(base, moved_c)) == uses_corrected
    assert (not torch.equal(base, moved_p)) == uses_predicted


def test_late_fusion_feeds_the_predicted_state_after_the_gru() -> None:
    model = _small_karnet(Fusion.LATE)
    assert model.fc_in.in_features == 128 + 4  # e_t and s^c_t before the GRU
    assert model.fc_out.in_features == 128 + 4  # h_t and s^p_t before the FC that feeds the decoder
    early = _small_karnet(Fusion.EARLY)
    assert (early.fc_in.in_features, early.fc_out.in_features) == (128 + 8, 128)


@pytest.mark.parametrize(
    ("kind", "features", "parameters"),
    [
        ("karnet", 288, 62_345),  # early fusion: [l̂_{t+1}, l_t] and the fused window's 4 x [s^c, s^p]
        ("karnet-none", 256, 58_249),  # no state fused: [l̂_{t+1}, l_t]
        ("latent", 128, 41_865),
        ("ekf", 32, 29_577),
    ],
)
def test_classifier_head_is_an_mlp_from_its_input_through_128_128_64_to_9(
    kind: str, features: int, parameters: int
) -> None:
    source = ClassifierInput(kind.removesuffix("-none"))
    fusion = Fusion.NONE if kind.endswith("-none") else Fusion.EARLY
    ae = AutoencoderConfig(widths=(2, 4))
    karnet = None if source is ClassifierInput.EKF else KARNetConfig(autoencoder=ae, fusion=fusion)
    assert in_features(source, karnet, window=4) == features
    model = ActionClassifier(ClassifierConfig(input=source, in_features=features, karnet=karnet))
    widths = [m.out_features for m in model.head if isinstance(m, nn.Linear)]
    assert widths == [128, 128, 64, 9]
    assert count_parameters(model.head) == parameters
    logits = model(torch.rand(5, 4, 1, 16, 16), torch.randn(5, 4, 4), torch.randn(5, 4, 4))
    assert logits.shape == (5, 9)
    # a state-alone branch only where the KARNet fuses the state, as large as the `ekf` head
    assert (model.state_head is not None) == (kind == "karnet")
    if model.state_head is not None:
        assert count_parameters(model.state_head) == 29_577


def test_fused_classifier_starts_as_its_state_alone_branch() -> None:
    """The head over every feature starts at zero: the first logits are the state branch's, whatever the
    latents, and the state branch reads the trailing window of states (the `ekf` features)."""
    karnet = KARNetConfig(autoencoder=AutoencoderConfig(widths=(2, 4)), fusion=Fusion.LATE)
    width = in_features(ClassifierInput.KARNET, karnet, window=4)
    model = ActionClassifier(ClassifierConfig(in_features=width, karnet=karnet))
    assert model.state_head is not None
    features = torch.randn(6, width)
    other_latents = features.clone()
    other_latents[:, :256] = torch.randn(6, 256)
    torch.testing.assert_close(model.classify(features), model.state_head(features[:, 256:]))
    torch.testing.assert_close(model.classify(other_latents), model.classify(features))


def test_classifier_keeps_its_karnet_frozen_and_in_eval_mode() -> None:
    karnet = KARNetConfig(autoencoder=AutoencoderConfig(widths=(2, 4)))
    model = ActionClassifier(ClassifierConfig(karnet=karnet)).train()
    assert model.features is not None
    assert not model.features.training
    assert not any(p.requires_grad for p in model.features.parameters())
    assert all(p.requires_grad for p in model.head.parameters())


def test_autoencoder_overfits_a_handful_of_frames(tiny_dataset: Path) -> None:
    from karnet_data.format.dataset import open_dataset
    from karnet_models.losses import Loss, reconstruction_loss
    from karnet_models.windows import Normaliser, WindowDataset

    dataset = open_dataset(tiny_dataset)
    frames = WindowDataset(dataset, "train", window=1, normaliser=Normaliser.from_dataset(dataset))
    x = torch.stack([frames[i]["frames"][0] for i in (0, 50)]).float() / 255.0  # two frames of two episodes
    torch.manual_seed(0)
    model = Autoencoder(AutoencoderConfig())
    optimizer = torch.optim.Adam(model.parameters(), lr=5e-3)
    losses = []
    for _ in range(10):
        loss = reconstruction_loss(Loss.MSSSIM, model(x), x)
        optimizer.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[0] > 0.75  # an untrained decoder is far from the frames
    assert losses[-1] < 0.6 * losses[0]  # ten steps: 1 - MS-SSIM about 0.84 -> 0.46


def test_smaller_frames_take_fewer_pairs_and_the_paper_s_last_widths() -> None:
    from karnet_models.autoencoder import widths_for

    assert widths_for(256) == (2, 4, 8, 16, 32, 64)
    assert widths_for(128) == (4, 8, 16, 32, 64)
    assert widths_for(64, (16, 32, 64, 64)) == (16, 32, 64, 64)
    with pytest.raises(ConfigError, match="--widths 16,32,64: 64 px frames take 4 widths"):
        widths_for(64, (16, 32, 64))
    with pytest.raises(ConfigError, match="--image-size 100: use a power of two"):
        widths_for(100)
    with pytest.raises(ConfigError, match="4 widths take 64 px frames, not image_size 128"):
        AutoencoderConfig(widths=(16, 32, 64, 64), image_size=128)


def test_a_spatial_latent_keeps_the_4x4_map_in_128_values() -> None:
    config = AutoencoderConfig(widths=(16, 32, 64, 64), latent=Latent.SPATIAL)
    model = Autoencoder(config).eval()
    with torch.no_grad():
        latent = model.encode(torch.rand(2, 1, 64, 64))
        assert model.encoder(torch.rand(2, 1, 64, 64)).shape == (2, 8, 4, 4)
        assert latent.shape == (2, 128) and model.decode(latent).shape == (2, 1, 64, 64)
    assert config.image_size == 64
    with pytest.raises(ConfigError, match="latent_dim 100 must be a multiple of 16"):
        AutoencoderConfig(latent=Latent.SPATIAL, latent_dim=100)


def test_the_mean_offset_starts_the_decoder_at_the_mean_frame() -> None:
    model = Autoencoder(AutoencoderConfig(widths=(2, 4))).eval()
    last_conv = model.decoder[-1][0]
    nn.init.zeros_(last_conv.weight)
    nn.init.zeros_(last_conv.bias)  # the decoder adds nothing: its output is sigmoid(offset)
    x = torch.rand(3, 1, 16, 16)
    with torch.no_grad():
        torch.testing.assert_close(model(x), torch.full_like(x, 0.5))  # zero offset until it is set
        mean = torch.linspace(0.0, 1.0, 256).view(1, 16, 16)
        model.set_mean_frame(mean)
        torch.testing.assert_close(model(x), mean.clamp(0.01, 0.99).expand_as(x))
    assert "mean_logit" in model.state_dict()  # saved with the weights
    off = Autoencoder(AutoencoderConfig(widths=(2, 4), mean_offset=False))
    assert "mean_logit" not in off.state_dict()
    with pytest.raises(ConfigError, match="set_mean_frame needs mean_offset=True"):
        off.set_mean_frame(mean)


def test_karnet_records_its_state_form() -> None:
    from karnet_data.config import from_dict, to_dict
    from karnet_models.windows import StateForm

    config = KARNetConfig(state=StateForm.EGO)
    assert to_dict(config)["state"] == "ego" and KARNetConfig().state is StateForm.PAPER
    assert from_dict(KARNetConfig, to_dict(config)) == config
