"""Camera frames to the training format: grayscale, square, 256x256, losslessly encoded.

Real frames are 4:3; `crop` (the default) takes the centred square so nothing is stretched, `squash`
resizes the whole frame (what the published code did). PNG is lossless; JPEG is there for size.
Reading frames back is the format's: `format.images.decode_image`.

PNG settings: zlib level 1 with the run-length strategy and the Up row filter encodes a 256x256 camera
frame in 0.34-0.48 of the time of level 1 with libpng's adaptive filters, and 4 % smaller, on textured,
smooth and real frames alike (benchmarks/png_settings.py; the Average filter, as fast on textured
frames, makes smooth ones 5 times larger). Recipes recorded before those two keys existed were built
with libpng's defaults (`RECORDED_BEFORE_STRATEGY`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from karnet_data.errors import ConfigError, SourceError
from karnet_data.records import ImageArray

PngStrategy = Literal["default", "filtered", "huffman", "rle", "fixed"]
PngFilter = Literal["adaptive", "none", "sub", "up", "avg", "paeth"]
_STRATEGIES: dict[str, int] = {
    "default": cv2.IMWRITE_PNG_STRATEGY_DEFAULT,
    "filtered": cv2.IMWRITE_PNG_STRATEGY_FILTERED,
    "huffman": cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
    "rle": cv2.IMWRITE_PNG_STRATEGY_RLE,
    "fixed": cv2.IMWRITE_PNG_STRATEGY_FIXED,
}
_FILTERS: dict[str, int] = {
    "adaptive": cv2.IMWRITE_PNG_ALL_FILTERS,
    "none": cv2.IMWRITE_PNG_FILTER_NONE,
    "sub": cv2.IMWRITE_PNG_FILTER_SUB,
    "up": cv2.IMWRITE_PNG_FILTER_UP,
    "avg": cv2.IMWRITE_PNG_FILTER_AVG,
    "paeth": cv2.IMWRITE_PNG_FILTER_PAETH,
}
# What a recorded image recipe without these keys was encoded with (OpenCV's defaults then).
RECORDED_BEFORE_STRATEGY = {"png_strategy": "default", "png_filter": "adaptive"}


@dataclass(frozen=True, kw_only=True)
class ImageConfig:
    size_px: int = 256
    resize: Literal["crop", "squash"] = "crop"
    codec: Literal["png", "jpeg"] = "png"
    png_compression: int = 1  # zlib level 0..9: 1 is ~3x faster than the default 3 for ~10 % more bytes
    png_strategy: PngStrategy = "rle"  # zlib's: run-length matches only, faster than "default" at level 1
    png_filter: PngFilter = "up"  # one row filter for every row; "adaptive" is libpng's per-row choice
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


def _png_params(config: ImageConfig) -> list[int]:
    return [
        cv2.IMWRITE_PNG_COMPRESSION, config.png_compression,
        cv2.IMWRITE_PNG_STRATEGY, _STRATEGIES[config.png_strategy],
        cv2.IMWRITE_PNG_FILTER, _FILTERS[config.png_filter],
    ]  # fmt: skip


def encode(image: ImageArray, config: ImageConfig) -> bytes:
    if config.codec == "png":
        ok, buf = cv2.imencode(".png", image, _png_params(config))
    else:
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality])
    if not ok:
        raise SourceError(f"could not encode a {image.shape} frame as {config.codec}")
    return bytes(buf)
