"""The action classifier: an MLP from features of a window to the nine action classes.

Inputs (`ClassifierInput`): `karnet`, the paper's `[l̂_{t+1}, l_t]` from a frozen KARNet (the prediction
after the window's last frame, and that frame's latent); `latent`, the autoencoder latent l_t alone;
`ekf`, the normalised EKF states of the window alone (T x [s^c, s^p], in the run's state form). The last
two are baselines.

The features are z-scored with the train split's mean and std (buffers, so a checkpoint carries them)
before the head: latents and states come in very different scales. Training and evaluation compute the
features once per split (`karnet_models.features`) and call `classify`; `forward` is the same on a batch
of windows.
"""

from __future__ import annotations

import enum
import itertools
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from karnet_data.format.schema import NUM_CLASSES
from karnet_models.karnet import KARNet, KARNetConfig
from karnet_models.metrics import ClassWeights


class ClassifierInput(enum.StrEnum):
    KARNET = "karnet"
    LATENT = "latent"
    EKF = "ekf"


@dataclass(frozen=True, kw_only=True)
class ClassifierConfig:
    input: ClassifierInput = ClassifierInput.KARNET
    in_features: int = 256
    hidden: tuple[int, ...] = (128, 128, 64)
    num_classes: int = NUM_CLASSES
    karnet: KARNetConfig | None = None  # the frozen feature network; None for `ekf`
    class_weights: ClassWeights = ClassWeights.BALANCED  # of the cross-entropy, from the train split


def in_features(kind: ClassifierInput, karnet: KARNetConfig | None, window: int, state_dim: int = 4) -> int:
    if kind is ClassifierInput.EKF:
        return window * 2 * state_dim
    latent = (karnet or KARNetConfig()).autoencoder.latent_dim
    return 2 * latent if kind is ClassifierInput.KARNET else latent


class ActionClassifier(nn.Module):
    """`features` (frozen, always in eval mode) feeding the trainable MLP `head`."""

    def __init__(self, config: ClassifierConfig) -> None:
        super().__init__()
        self.config = config
        self.features = KARNet(config.karnet) if config.karnet is not None else None
        if self.features is not None:
            self.features.requires_grad_(False)
        widths = (config.in_features, *config.hidden)
        layers: list[nn.Module] = []
        for w_in, w_out in itertools.pairwise(widths):
            layers += [nn.Linear(w_in, w_out), nn.ReLU(inplace=True)]
        self.head = nn.Sequential(*layers, nn.Linear(widths[-1], config.num_classes))
        self.feature_mean: Tensor
        self.feature_std: Tensor
        self.register_buffer("feature_mean", torch.zeros(config.in_features))
        self.register_buffer("feature_std", torch.ones(config.in_features))

    def set_scaling(self, features: Tensor) -> None:
        """Z-score the head's input with the mean and std of (N, F) train features."""
        self.feature_mean.copy_(features.mean(dim=0))
        self.feature_std.copy_(features.std(dim=0).clamp_min(1e-6))  # a constant feature is only centred

    def train(self, mode: bool = True) -> ActionClassifier:
        super().train(mode)
        if self.features is not None:
            self.features.eval()  # frozen: BatchNorm keeps the statistics it was trained with
        return self

    @torch.no_grad()
    def extract(self, frames: Tensor, state_c: Tensor, state_p: Tensor) -> Tensor:
        """(B, T, ...) window -> (B, F) input features."""
        kind = self.config.input
        if kind is ClassifierInput.EKF:
            return torch.cat([state_c, state_p], dim=-1).flatten(1)  # (B, T * 2S)
        if self.features is None:
            raise ValueError(f"classifier input {kind} needs a KARNet")
        latents = self.features.encode(frames)  # (B, T, L)
        if kind is ClassifierInput.LATENT:
            return latents[:, -1]
        predicted = self.features.predict_latents(latents, state_c, state_p)
        return torch.cat([predicted[:, -1], latents[:, -1]], dim=-1)  # (B, 2L): [l̂_{t+1}, l_t]

    def classify(self, features: Tensor) -> Tensor:
        """(B, F) features from `extract` -> (B, classes) logits."""
        logits: Tensor = self.head((features - self.feature_mean) / self.feature_std)
        return logits

    def forward(self, frames: Tensor, state_c: Tensor, state_p: Tensor) -> Tensor:
        return self.classify(self.extract(frames, state_c, state_p))  # (B, classes)
