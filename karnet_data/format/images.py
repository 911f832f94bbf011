"""A frame's image bytes read back: the one decoder, for every reader of the format.

The writer's side (grayscale, square, encode) is stages/images.py. A shard stores a frame as
`struct<bytes, path>` (schema.IMAGE_TYPE, what `datasets` decodes as Image()); `image_bytes` takes the
encoded bytes out of such a column, `image_value` makes one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa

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


def image_value(data: bytes) -> dict[str, Any]:
    """A shard's `image` value: the encoded bytes, no file name (the frame lives in the shard)."""
    return {"bytes": data, "path": None}


def image_bytes(column: pa.Array | pa.ChunkedArray) -> list[bytes]:
    """The encoded bytes of an `image` column, one per row."""
    import pyarrow.compute as pc  # lazy: ~40 ms of imports that an ingest never needs

    values: list[bytes] = pc.struct_field(column, "bytes").to_pylist()
    return values
