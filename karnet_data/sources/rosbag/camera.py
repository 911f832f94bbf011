"""Camera frames: `sensor_msgs/CompressedImage` and `sensor_msgs/Image` messages to grayscale.

JPEG/PNG bytes are decoded with OpenCV (a JPEG without its end marker, or no bytes, counts as corrupt); raw
images are converted by encoding, step and endianness (16-bit images keep their high byte). A
corrupt frame decodes to None for the caller to count; an unsupported encoding is a SourceError
that names it and the supported ones.

`compressed_data` takes a ROS1 CompressedImage's JPEG bytes straight from the message (a view, no
copy, no message object) where the connection's definition is the standard one: what rosbags'
deserialiser would give as `data`, or None to let it deserialise the message instead.
"""

from __future__ import annotations

import struct
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from karnet_data.errors import SourceError
from karnet_data.records import ImageArray

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
CAMERA_TYPES = (COMPRESSED_TYPE, IMAGE_TYPE)

_GRAY_CONVERSIONS: dict[str, tuple[int, int | None]] = {
    # encoding -> (channels, cv2 conversion to gray or None)
    "mono8": (1, None),
    "8UC1": (1, None),
    "bgr8": (3, cv2.COLOR_BGR2GRAY),
    "8UC3": (3, cv2.COLOR_BGR2GRAY),
    "rgb8": (3, cv2.COLOR_RGB2GRAY),
    "bgra8": (4, cv2.COLOR_BGRA2GRAY),
    "8UC4": (4, cv2.COLOR_BGRA2GRAY),
    "rgba8": (4, cv2.COLOR_RGBA2GRAY),
}
_SIXTEEN_BIT = ("mono16", "16UC1")
SUPPORTED_ENCODINGS = (*_GRAY_CONVERSIONS, *_SIXTEEN_BIT)


def decode_compressed(data: npt.NDArray[np.uint8]) -> ImageArray | None:
    """JPEG/PNG bytes to grayscale; None when corrupt (a JPEG without its end marker is corrupt)."""
    buf = np.asarray(data, dtype=np.uint8).reshape(-1)
    if len(buf) == 0:  # an empty message: OpenCV raises on it rather than returning None
        return None
    if len(buf) >= 2 and buf[0] == 0xFF and buf[1] == 0xD8 and not _has_jpeg_end(buf):
        return None
    try:
        image = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    except cv2.error:  # bytes OpenCV refuses outright: a corrupt frame like any other
        return None
    return None if image is None else np.ascontiguousarray(image, dtype=np.uint8)


def _has_jpeg_end(buf: npt.NDArray[np.uint8]) -> bool:
    tail = buf[-64:]
    nonzero = np.flatnonzero(tail)
    if len(nonzero) < 2:
        return False
    last = nonzero[-1]
    return bool(tail[last] == 0xD9 and last >= 1 and tail[last - 1] == 0xFF)


def decode_raw(message: Any, where: str) -> ImageArray | None:
    """A sensor_msgs/Image to grayscale by encoding, step and is_bigendian; None if corrupt."""
    encoding = str(message.encoding)
    height, width, step = int(message.height), int(message.width), int(message.step)
    data = np.asarray(message.data, dtype=np.uint8)
    if encoding in _SIXTEEN_BIT:
        rows = _rows(data, height, step, width * 2)
        if rows is None:
            return None
        wide = rows.view(">u2" if message.is_bigendian else "<u2")
        high: npt.NDArray[np.uint8] = (wide >> 8).astype(np.uint8)
        return high
    if encoding not in _GRAY_CONVERSIONS:
        raise SourceError(
            f"{where}: image encoding {encoding!r} is not supported (supported: "
            f"{', '.join(SUPPORTED_ENCODINGS)}); choose another camera topic in the topic map"
        )
    channels, conversion = _GRAY_CONVERSIONS[encoding]
    rows = _rows(data, height, step, width * channels)
    if rows is None:
        return None
    if conversion is None:
        return np.ascontiguousarray(rows)
    colour = np.ascontiguousarray(rows).reshape(height, width, channels)
    return np.asarray(cv2.cvtColor(colour, conversion), dtype=np.uint8)


def _rows(data: npt.NDArray[np.uint8], height: int, step: int, row_bytes: int) -> ImageArray | None:
    if height <= 0 or row_bytes <= 0 or step < row_bytes or len(data) < height * step:
        return None
    out: ImageArray = data[: height * step].reshape(height, step)[:, :row_bytes]
    return out


_U32 = struct.Struct("<I")
_STANDARD = {  # a type's fields as (name, node type, type name): rosbags field definitions, simplified
    COMPRESSED_TYPE: (("header", 2, "std_msgs/msg/Header"), ("format", 1, "string"), ("data", 4, "uint8")),
    "std_msgs/msg/Header": (
        ("seq", 1, "uint32"),
        ("stamp", 2, "builtin_interfaces/msg/Time"),
        ("frame_id", 1, "string"),
    ),
}


def standard_compressed(store: Any) -> bool:
    """Whether `store` (a connection's typestore) defines CompressedImage and its header as the
    standard `Header header, string format, uint8[] data`: the layout `compressed_data` reads."""
    try:
        return all(_simple(store.get_msgdef(name).fields) == fields for name, fields in _STANDARD.items())
    except Exception:  # the type is not in the store as expected
        return False


def _simple(fields: Any) -> tuple[tuple[str, int, str], ...]:
    out = []
    for name, (kind, detail) in fields:
        if int(kind) == 4:  # a sequence: its item's base type
            kind, detail = 4, detail[0][1]
        out.append((name, int(kind), detail if isinstance(detail, str) else str(detail[0])))
    return tuple(out)


def compressed_data(raw: bytes, max_sequence: int) -> memoryview | None:
    """`data` of a standard ROS1 CompressedImage, read from its bytes; None where rosbags must
    deserialise it (a short or padded message, a non-ASCII string, a count past the end)."""
    n, pos = len(raw), 12  # header.seq, header.stamp
    for _ in range(2):  # header.frame_id, format
        if pos + 4 > n:
            return None
        (length,) = _U32.unpack_from(raw, pos)
        pos += 4 + length
        if pos > n or not raw[pos - length : pos].isascii():
            return None
    if pos + 4 > n:
        return None
    (count,) = _U32.unpack_from(raw, pos)
    if pos + 4 + count != n or count > max_sequence:
        return None
    return memoryview(raw)[pos + 4 :]
