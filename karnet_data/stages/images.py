"""Camera frames to the training format: grayscale, square, 256x256, losslessly encoded.

Real frames are 4:3; `crop` (the default) takes the centred square so nothing is stretched, `squash`
resizes the whole frame (what the published code did). PNG is lossless; JPEG is there for size.
Reading frames back is the format's: `format.images.decode_image`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from karnet_data.errors import ConfigError, SourceError
from karnet_data.records import ImageArray


@dataclass(frozen=True, kw_only=True)
class ImageConfig:
    size_px: int = 256
    resize: Literal["crop", "squash"] = "crop"
    codec: Literal["png", "jpeg"] = "png"
    png_compression: int = 1  # zlib level 0..9: 1 is ~3x faster than the default 3 for ~10 % more bytes
    jpeg_quality: int = 95

    def __post_init__(self) -> None:
        if not 16 <= self.size_px <= 4096:
            raise ConfigError(f"image size_px must be in 16..4096, got {self.size_px}")
        if not 0 <= self.png_compression <= 9:
            raise ConfigError(f"png_compression must be in 0..9, got {self.png_compression}")


def to_square(image: ImageArray, config: ImageConfig) -> ImageArray:
    """Grayscale (H, W) uint8 to (size, size): centre crop or squash, INTER_AREA when shrinking."""
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"expected a (H, W) uint8 grayscale frame, got {image.shape} {image.dtype}")
    h, w = image.shape
    if config.resize == "crop" and h != w:
        side = min(h, w)
        top, left = (h - side) // 2, (w - side) // 2
        image = image[top : top + side, left : left + side]
    size = config.size_px
    if image.shape == (size, size):
        return image
    shrinking = image.shape[0] > size or image.shape[1] > size
    interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    return np.asarray(cv2.resize(image, (size, size), interpolation=interpolation), dtype=np.uint8)


def encode(image: ImageArray, config: ImageConfig) -> bytes:
    if config.codec == "png":
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, config.png_compression])
    else:
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality])
    if not ok:
        raise SourceError(f"could not encode a {image.shape} frame as {config.codec}")
    return bytes(buf)
