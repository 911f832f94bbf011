"""A frame's image bytes read back: the one decoder, for every reader of the format.

The writer's side (grayscale, square, encode) is stages/images.py.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from karnet_data.errors import DatasetError
from karnet_data.records import ImageArray


def decode_image(data: bytes, where: Path | str | None = None) -> ImageArray:
    """Encoded frame bytes (PNG or JPEG, a shard's `image`) to the stored (H, W) uint8 grayscale array.

    Decoded unchanged, without colour conversion, so a reader that checks the shape sees what the shard
    holds. `where` (the shard) names the file in the error.
    """
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        prefix = f"{where}: " if where is not None else ""
        raise DatasetError(f"{prefix}a frame's image bytes do not decode as PNG or JPEG; rebuild the dataset")
    return np.asarray(image, dtype=np.uint8)
