"""The convolutional autoencoder of the paper: 1x256x256 frame <-> 128 latent, and its smaller variants.

Encoder: pairs of 3x3 convs (stride 2 then stride 1) that halve the side and set the width (the paper's
2, 4, 8, 16, 32, 64), down to a 4x4 map, then the latent. Every conv is followed by BatchNorm and ReLU.
The decoder mirrors it with transposed convs; its last conv feeds a sigmoid, so a frame comes back in
[0, 1]. The depth follows the frame size: one pair per halving from `image_size` to 4.

Two options the paper does not have, for frames a CPU can learn (measured in issue 11):
- `latent`: `vector` is the paper's stride-2, padding-0 conv from the 4x4 map to 128x1x1; `spatial`
  keeps the 4x4 map and squeezes it with a 1x1 conv to latent_dim / 16 channels (128 = 8x4x4 values),
  so the latent keeps where things are, and the decoder starts with a 1x1 conv back.
- `mean_offset`: the sigmoid takes the last conv plus logit(mean training frame), a fixed per-pixel
  offset (a buffer, set by `set_mean_frame`, zero until then), so an untrained decoder already draws
  the mean frame, the baseline it has to beat, rather than flat grey.
"""

from __future__ import annotations

import enum
import itertools
from dataclasses import dataclass
from typing import cast

import torch
from torch import Tensor, nn

from karnet_data.errors import ConfigError

PAPER_WIDTHS = (2, 4, 8, 16, 32, 64)
IMAGE_SIZES = (256, 128, 64)
_MAP = 4  # side of the encoder's last feature map


class Latent(enum.StrEnum):
    VECTOR = "vector"  # the paper's 128x1x1
    SPATIAL = "spatial"  # (latent_dim / 16)x4x4


@dataclass(frozen=True, kw_only=True)
class AutoencoderConfig:
    latent_dim: int = 128
    widths: tuple[int, ...] = PAPER_WIDTHS  # one conv pair per width, each halves the side
    in_channels: int = 1
    latent: Latent = Latent.VECTOR
    mean_offset: bool = True  # decoder output = sigmoid(out + logit(mean training frame))
    # The side of the frames it takes, 4 * 2**len(widths) (256 for the paper's six pairs); 0 fills it in,
    # so config.json says it.
    image_size: int = 0

    def __post_init__(self) -> None:
        if self.latent_dim < 1 or not self.widths or min(self.widths) < 1:
            raise ConfigError(f"autoencoder: latent_dim and widths must be positive, got {self}")
        side = _MAP << len(self.widths)
        if self.image_size == 0:
            object.__setattr__(self, "image_size", side)  # frozen: the one derived field
        elif self.image_size != side:
            raise ConfigError(
                f"autoencoder: {len(self.widths)} widths take {side} px frames, not image_size {self.image_size}"
            )
        if self.latent is Latent.SPATIAL and self.latent_dim % (_MAP * _MAP):
            raise ConfigError(
                f"autoencoder: a spatial latent is a {_MAP}x{_MAP} map, latent_dim {self.latent_dim} "
                f"must be a multiple of {_MAP * _MAP}"
            )


def widths_for(image_size: int, widths: tuple[int, ...] | None = None) -> tuple[int, ...]:
    """The widths for frames of `image_size`: `widths` checked against the size, or the paper's last
    ones (its 4x4 map keeps 64 channels: 128 px -> 4, 8, 16, 32, 64)."""
    pairs = image_size.bit_length() - _MAP.bit_length()
    if image_size < 2 * _MAP or _MAP << pairs != image_size:
        raise ConfigError(
            f"--image-size {image_size}: use a power of two, one of {', '.join(map(str, IMAGE_SIZES))}"
        )
    if widths is None:
        if pairs > len(PAPER_WIDTHS):
            raise ConfigError(f"--image-size {image_size}: give --widths with {pairs} values")
        return PAPER_WIDTHS[len(PAPER_WIDTHS) - pairs :]
    if len(widths) != pairs:
        raise ConfigError(
            f"--widths {','.join(map(str, widths))}: {image_size} px frames take {pairs} widths "
            f"(one per halving down to {_MAP}x{_MAP}), got {len(widths)}"
        )
    return widths


def _conv(c_in: int, c_out: int, *, stride: int, padding: int = 1, kernel: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=padding),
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
    mean_logit: Tensor

    def __init__(self, config: AutoencoderConfig) -> None:
        super().__init__()
        self.config = config
        channels = (config.in_channels, *config.widths)
        spatial = config.latent is Latent.SPATIAL
        squeezed = config.latent_dim // (_MAP * _MAP)
        encoder: list[nn.Module] = []
        for c_in, c_out in itertools.pairwise(channels):
            encoder += [_conv(c_in, c_out, stride=2), _conv(c_out, c_out, stride=1)]
        if spatial:
            encoder.append(_conv(channels[-1], squeezed, stride=1, padding=0, kernel=1))  # 4x4 kept
        else:
            encoder.append(_conv(channels[-1], config.latent_dim, stride=2, padding=0))  # 4x4 -> 1x1
        self.encoder = nn.Sequential(*encoder)

        first = (
            _conv(squeezed, channels[-1], stride=1, padding=0, kernel=1)
            if spatial
            else _deconv(config.latent_dim, channels[-1], stride=2, padding=0)
        )
        decoder: list[nn.Module] = [first]
        for k in range(len(channels) - 1, 0, -1):  # mirror pair k: width k -> width k-1, side x2
            decoder += [
                _deconv(channels[k], channels[k], stride=1),
                _deconv(channels[k], channels[k - 1], stride=2, last=k == 1),
            ]
        self.decoder = nn.Sequential(*decoder)
        if config.mean_offset:
            side = config.image_size
            self.register_buffer("mean_logit", torch.zeros(1, config.in_channels, side, side))

    @torch.no_grad()
    def set_mean_frame(self, frame: Tensor) -> None:
        """(C, H, W) mean training frame in [0, 1] -> the decoder's fixed offset logit(frame)."""
        if not self.config.mean_offset:
            raise ConfigError("autoencoder: set_mean_frame needs mean_offset=True in its config")
        p = frame.to(self.mean_logit).clamp(0.01, 0.99)  # a logit of 0 or 1 would be infinite
        self.mean_logit.copy_(torch.log(p / (1 - p)).expand_as(self.mean_logit))

    def encode(self, frames: Tensor) -> Tensor:
        """(N, 1, H, W) in [0, 1] -> (N, L)."""
        latent: Tensor = self.encoder(frames)  # (N, L, 1, 1) or (N, L/16, 4, 4)
        return latent.flatten(1)

    def decode(self, latent: Tensor) -> Tensor:
        """(N, L) -> (N, 1, H, W) in [0, 1]."""
        if self.config.latent is Latent.SPATIAL:
            z = latent.view(latent.shape[0], -1, _MAP, _MAP)
        else:
            z = latent[:, :, None, None]
        if not self.config.mean_offset:
            frames: Tensor = self.decoder(z)
            return frames
        last_conv = cast(nn.Sequential, self.decoder[-1])[0]  # the sigmoid's input, offset by logit(mean)
        return torch.sigmoid(last_conv(self.decoder[:-1](z)) + self.mean_logit)

    def forward(self, frames: Tensor) -> Tensor:
        return self.decode(self.encode(frames))  # (N, 1, H, W)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
