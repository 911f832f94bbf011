"""`camera.compressed_data` gives a CompressedImage's `data` as rosbags does, or None to leave it to rosbags."""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from karnet_data.sources.rosbag.bag_reader import BagSet
from karnet_data.sources.rosbag.camera import COMPRESSED_TYPE, compressed_data, standard_compressed
from tests.karnet_data import bag_factory as bf

LIMIT = 2**32


def check_bag(path: Path) -> int:
    """Every CompressedImage of the bag: the raw read equals the deserialised data; frames read raw."""
    read = 0
    with BagSet([str(path)]) as bags:
        for conns in bags.topics().values():
            for bag, conn in conns:
                if conn.msgtype != COMPRESSED_TYPE:
                    continue
                assert standard_compressed(bags.typestore(bag, conn))
                for msg in bags.messages([(bag, conn)]):
                    data = compressed_data(msg.raw, LIMIT)
                    assert data is not None and bytes(data) == bytes(
                        np.asarray(bags.deserialize(msg).data, np.uint8)
                    )
                    read += 1
    return read


def test_the_frames_of_a_udacity_bag_read_raw(tmp_path: Path) -> None:
    (path,) = bf.write_drive(tmp_path, bf.BagSpec(duration_s=1.0, texture=12.0)).paths
    assert check_bag(path) == 20


def test_the_real_compressed_frames_read_raw(real_fixtures: Path) -> None:
    read = check_bag(real_fixtures / "ctu_image_transport_codecs_compressed.bag")
    read += check_bag(real_fixtures / "edge_cases" / "duckietown_sim_single_compressedimage_zero_stamp.bag")
    assert read == 5


def message(frame_id: bytes = b"cam", fmt: bytes = b"jpeg", data: bytes = b"\xff\xd8..\xff\xd9") -> bytes:
    header = struct.pack("<III", 1, 2, 3) + struct.pack("<I", len(frame_id)) + frame_id
    return header + struct.pack("<I", len(fmt)) + fmt + struct.pack("<I", len(data)) + data


@pytest.mark.parametrize(
    "raw",
    [
        message()[:-1],  # data count past the end
        message() + b"\0",  # a trailing byte
        message(frame_id="caméra".encode()),  # not ASCII: rosbags decodes it
        message(fmt=b"\xff"),  # not UTF-8: rosbags refuses it
        message()[:14],
        b"",
    ],
)
def test_bytes_that_do_not_fit_are_left_to_rosbags(raw: bytes) -> None:
    assert compressed_data(raw, LIMIT) is None


def test_a_fitting_message_gives_its_data_and_a_count_over_the_limit_does_not() -> None:
    raw = message(data=b"abcdef")
    assert bytes(compressed_data(raw, LIMIT) or b"?") == b"abcdef"
    assert compressed_data(raw, 5) is None
    store = get_typestore(Stores.ROS1_NOETIC)
    decoded: Any = store.deserialize_ros1(raw, COMPRESSED_TYPE)
    assert bytes(decoded.data) == b"abcdef"


def test_only_the_standard_definition_is_read_raw() -> None:
    assert standard_compressed(get_typestore(Stores.ROS1_NOETIC))
    assert not standard_compressed(get_typestore(Stores.EMPTY))
    other = get_typestore(Stores.EMPTY)
    other.register(get_types_from_msg("std_msgs/Header header\nuint8[] data\nstring format", COMPRESSED_TYPE))
    other.register(get_types_from_msg("uint32 seq\ntime stamp\nstring frame_id", "std_msgs/msg/Header"))
    assert not standard_compressed(other)  # data before format: another layout
