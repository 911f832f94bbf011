"""The action classifier: an MLP from frozen features of a window to the nine action classes.

Inputs (`ClassifierInput`, karnet_models.features): `karnet`, the paper's `[l̂_{t+1}, l_t]` from a frozen
KARNet (the prediction after the window's last frame, and that frame's latent), and the window's states
where the KARNet fuses them (read also by a state-alone branch, see `ActionClassifier`); `latent`, the autoencoder
latent l_t alone; `ekf`, the normalised EKF states of the window alone (T x [s^c, s^p], in the run's
state form). The last two are baselines.

The features are z-scored with the train split's mean and std (buffers, so a checkpoint carries them)
before the head: latents and states come in very different scales. Training and evaluation compute the
features once per split (`karnet_models.features`) and call `classify`; `forward` is the same on a batch
of windows.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from karnet_data.format.schema import NUM_CLASSES
from karnet_models.features import (
    FeatureInput,
    FrozenFeatures,
    feature_width,
    mlp,
    robust_scaling,
    sees_state,
)
from karnet_models.karnet import KARNet, KARNetConfig
from karnet_models.metrics import ClassWeights

ClassifierInput = FeatureInput  # the classifier's name for its frozen features (config.json's `input`)


@dataclass(frozen=True, kw_only=True)
class ClassifierConfig:
    input: ClassifierInput = ClassifierInput.KARNET
    in_features: int = 256
    hidden: tuple[int, ...] = (128, 128, 64)
    num_classes: int = NUM_CLASSES
    karnet: KARNetConfig | None = None  # the frozen feature network; None for `ekf`
    class_weights: ClassWeights = ClassWeights.BALANCED  # of the cross-entropy, from the train split
    label_ahead_s: float = 0.0  # the class predicted: the action this many seconds after the window


def in_features(kind: ClassifierInput, karnet: KARNetConfig | None, window: int, state_dim: int = 4) -> int:
    return feature_width(kind, karnet, window, state_dim)


def state_width(config: ClassifierConfig) -> int:
    """How many of a `karnet` head's features are the fused window's states (0 where the KARNet fuses
    none, and for the `ekf` and `latent` inputs): the trailing T x [s^c, s^p] of `features.with_state`."""
    if config.input is not ClassifierInput.KARNET or config.karnet is None or not sees_state(config.karnet):
        return 0
    return config.in_features - 2 * config.karnet.autoencoder.latent_dim


class ActionClassifier(nn.Module):
    """`features` (frozen, always in eval mode) feeding the trainable MLP `head`.

    On a KARNet that fuses the state, a second MLP `state_head` reads the window's states alone and the
    logits are its output plus `head`'s over every feature, `head`'s last layer starting at zero: the
    head starts as the state-alone model and the images add what the state cannot say, instead of the
    latents' 256 numbers drowning the state's 32 (results/standard's features, weight decay 1e-2, 3
    seeds: early fusion 0.72 -> 0.76 balanced, the state alone 0.76)."""

    def __init__(self, config: ClassifierConfig) -> None:
        super().__init__()
        self.config = config
        self.features = KARNet(config.karnet) if config.karnet is not None else None
        if self.features is not None:
            self.features.requires_grad_(False)
        self.head = mlp((config.in_features, *config.hidden, config.num_classes))
        self.states = state_width(config)
        self.state_head = mlp((self.states, *config.hidden, config.num_classes)) if self.states else None
        if self.state_head is not None:
            last = self.head[-1]
            assert isinstance(last, nn.Linear)
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
        self.feature_mean: Tensor
        self.feature_std: Tensor
        self.register_buffer("feature_mean", torch.zeros(config.in_features))
        self.register_buffer("feature_std", torch.ones(config.in_features))

    def set_scaling(self, features: Tensor) -> None:
        """Z-score the head's input with the (N, F) train features' robust scaling (`robust_scaling`)."""
        mean, std = robust_scaling(features)
        self.feature_mean.copy_(mean)
        self.feature_std.copy_(std)

    def head_parameters(self) -> list[nn.Parameter]:
        """What training moves: the MLP over every feature and the state-alone branch (the frozen network
        stays as it is)."""
        branch = list(self.state_head.parameters()) if self.state_head is not None else []
        return [*self.head.parameters(), *branch]

    def train(self, mode: bool = True) -> ActionClassifier:
        super().train(mode)
        if self.features is not None:
            self.features.eval()  # frozen: BatchNorm keeps the statistics it was trained with
        return self

    @property
    def frozen(self) -> FrozenFeatures:
        return FrozenFeatures(self.config.input, self.features)

    def extract(self, frames: Tensor, state_c: Tensor, state_p: Tensor) -> Tensor:
        """(B, T, ...) window -> (B, F) input features."""
        return self.frozen.extract(frames, state_c, state_p)

    def classify(self, features: Tensor) -> Tensor:
        """(B, F) features from `extract` -> (B, classes) logits."""
        scaled = (features - self.feature_mean) / self.feature_std
        logits: Tensor = self.head(scaled)
        if self.state_head is not None:
            logits = logits + self.state_head(scaled[:, -self.states :])
        return logits

    def forward(self, frames: Tensor, state_c: Tensor, state_p: Tensor) -> Tensor:
        return self.classify(self.extract(frames, state_c, state_p))  # (B, classes)
