"""The convolutional autoencoder of the paper: 1x256x256 frame <-> 128 latent.

Encoder: pairs of 3x3 convs (stride 2 then stride 1) that halve the side and set the width
(2, 4, 8, 16, 32, 64), then one stride-2, padding-0 conv from 64x4x4 to the latent (128x1x1). Every conv
is followed by BatchNorm and ReLU. The decoder mirrors it with transposed convs; its last conv feeds a
sigmoid instead, so a frame comes back in [0, 1].
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

from torch import Tensor, nn

from karnet_data.errors import ConfigError


@dataclass(frozen=True, kw_only=True)
class AutoencoderConfig:
    latent_dim: int = 128
    widths: tuple[int, ...] = (2, 4, 8, 16, 32, 64)  # one conv pair per width, each halves the side
    in_channels: int = 1

    def __post_init__(self) -> None:
        if self.latent_dim < 1 or not self.widths or min(self.widths) < 1:
            raise ConfigError(f"autoencoder: latent_dim and widths must be positive, got {self}")

    @property
    def image_size(self) -> int:
        """The side the encoder maps to 1x1: 4 * 2**pairs (256 for the paper's six pairs)."""
        return 4 << len(self.widths)


def _conv(c_in: int, c_out: int, *, stride: int, padding: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=padding),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


def _deconv(c_in: int, c_out: int, *, stride: int, padding: int = 1, last: bool = False) -> nn.Sequential:
    # stride 2 with output_padding 1 exactly doubles the side (the mirror of a stride-2 conv)
    conv = nn.ConvTranspose2d(c_in, c_out, 3, stride=stride, padding=padding, output_padding=stride - 1)
    if last:
        return nn.Sequential(conv, nn.Sigmoid())
    return nn.Sequential(conv, nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class Autoencoder(nn.Module):
    def __init__(self, config: AutoencoderConfig) -> None:
        super().__init__()
        self.config = config
        channels = (config.in_channels, *config.widths)
        encoder: list[nn.Module] = []
        for c_in, c_out in itertools.pairwise(channels):
            encoder += [_conv(c_in, c_out, stride=2), _conv(c_out, c_out, stride=1)]
        encoder.append(_conv(channels[-1], config.latent_dim, stride=2, padding=0))  # 4x4 -> 1x1
        self.encoder = nn.Sequential(*encoder)

        decoder: list[nn.Module] = [_deconv(config.latent_dim, channels[-1], stride=2, padding=0)]
        for k in range(len(channels) - 1, 0, -1):  # mirror pair k: width k -> width k-1, side x2
            decoder += [
                _deconv(channels[k], channels[k], stride=1),
                _deconv(channels[k], channels[k - 1], stride=2, last=k == 1),
            ]
        self.decoder = nn.Sequential(*decoder)

    def encode(self, frames: Tensor) -> Tensor:
        """(N, 1, H, W) in [0, 1] -> (N, L)."""
        latent: Tensor = self.encoder(frames)  # (N, L, 1, 1)
        return latent.flatten(1)

    def decode(self, latent: Tensor) -> Tensor:
        """(N, L) -> (N, 1, H, W) in [0, 1]."""
        frames: Tensor = self.decoder(latent[:, :, None, None])
        return frames

    def forward(self, frames: Tensor) -> Tensor:
        return self.decode(self.encode(frames))  # (N, 1, H, W)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
