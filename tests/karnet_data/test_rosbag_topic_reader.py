"""`read_signals` with the numpy field reader gives the signals that deserialising every message gives:
same rows in the same order, same stamps, same counts, for clean and faulty drives, in any batch size."""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from karnet_data.records import DriveSignals
from karnet_data.sources.rosbag import topic_reader
from karnet_data.sources.rosbag.bag_reader import BagSet, Message
from karnet_data.sources.rosbag.udacity import UdacitySource
from tests.karnet_data import bag_factory as bf


def signals_of(folder: Path, monkeypatch: pytest.MonkeyPatch, *, fast: bool, batch: int) -> DriveSignals:
    with monkeypatch.context() as m:
        m.setattr(topic_reader, "BATCH", batch)
        if not fast:
            m.setattr(topic_reader.TopicReader, "_compile", lambda self, msg: None)
        (drive,) = UdacitySource([folder]).drives()
        return drive.read_signals()


def assert_same(a: DriveSignals, b: DriveSignals) -> None:
    assert a.counts == b.counts and a.notes == b.notes
    assert np.array_equal(a.camera_t_ns, b.camera_t_ns)
    assert sorted(a.streams) == sorted(b.streams)
    for name, stream in a.streams.items():
        other = b.streams[name]
        assert stream.columns == other.columns and stream.stamp_source == other.stamp_source
        assert stream.t_ns.tobytes() == other.t_ns.tobytes(), name
        assert stream.values.tobytes() == other.values.tobytes(), name  # bit for bit, NaN included


def edit_messages(monkeypatch: pytest.MonkeyPatch, edit: Callable[[int, Message], Message]) -> None:
    """Every message a BagSet reads passes through `edit(k, msg)` (k: its place in its bag)."""
    real_read = BagSet._read

    def read(self: BagSet, path: str, conns: Any) -> Iterator[Message]:
        for k, msg in enumerate(real_read(self, path, conns)):
            yield edit(k, msg)

    monkeypatch.setattr(BagSet, "_read", read)


SPECS = {
    "clean": bf.BagSpec(duration_s=3.0),
    "faults": bf.BagSpec(
        duration_s=3.0, imu_nan=(5, 70), imu_swapped=(20,), gnss_gap_s=(1.0, 2.5), twist=True
    ),
    "two bags": bf.BagSpec(duration_s=3.0, split="time", brake_info=False),
    "zero stamps": bf.BagSpec(duration_s=3.0, all_zero_stamps=True),
}


@pytest.mark.parametrize("name", sorted(SPECS))
@pytest.mark.parametrize("batch", [7, 4096])
def test_the_fast_reader_gives_the_deserialised_signals(
    name: str, batch: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    bf.write_drive(tmp_path, SPECS[name])
    fast = signals_of(tmp_path, monkeypatch, fast=True, batch=batch)
    assert_same(fast, signals_of(tmp_path, monkeypatch, fast=False, batch=batch))
    assert len(fast.streams["imu"]) > 100


def test_undecodable_messages_between_read_ones_are_skipped_in_place(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every 13th IMU and steering message cut short: rosbags refuses those, the rest keep their order."""
    bf.write_drive(tmp_path, bf.BagSpec(duration_s=3.0))

    def damaged(k: int, msg: Message) -> Message:
        cut = msg.connection.topic in ("/vehicle/imu/data_raw", "/vehicle/steering_report") and k % 13 == 0
        return msg._replace(raw=msg.raw[:-2]) if cut else msg

    edit_messages(monkeypatch, damaged)
    fast = signals_of(tmp_path, monkeypatch, fast=True, batch=50)
    assert_same(fast, signals_of(tmp_path, monkeypatch, fast=False, batch=50))
    assert fast.counts["imu_undecodable"] > 10 and fast.counts["steering_undecodable"] > 5


def _edited(raw: bytes, offset: int, fmt: str, *values: float) -> bytes:
    """`raw` with `values` packed at `offset` past its header (whose frame_id length it reads)."""
    at = 16 + struct.unpack_from("<I", raw, 12)[0] + offset
    out = bytearray(raw)
    struct.pack_into(fmt, out, at, *values)
    return bytes(out)


def test_unknown_orientations_and_fixless_fixes_count_as_when_deserialised(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """IMU orientation covariance[0] = -1 or |q|² < 0.25 (NaN orientation, counted), GNSS status -1 (dropped)."""
    bf.write_drive(tmp_path, bf.BagSpec(duration_s=6.0))

    def edited(k: int, msg: Message) -> Message:
        raw, topic = msg.raw, msg.connection.topic
        if topic == "/vehicle/imu/data_raw" and k % 11 == 0:
            raw = _edited(raw, 32, "<d", -1.0)  # orientation_covariance[0], after the quaternion
        elif topic == "/vehicle/imu/data_raw" and k % 17 == 0:
            raw = _edited(raw, 0, "<4d", 0.1, 0.0, 0.0, 0.1)
        elif topic == "/vehicle/gps/fix" and k % 3 == 0:
            raw = _edited(raw, 0, "<b", -1)  # status.status: no fix
        return msg._replace(raw=raw)

    edit_messages(monkeypatch, edited)
    fast = signals_of(tmp_path, monkeypatch, fast=True, batch=64)
    assert_same(fast, signals_of(tmp_path, monkeypatch, fast=False, batch=64))
    assert fast.counts["imu_orientation_unknown"] > 50 and fast.counts["gnss_no_fix"] > 1


def test_another_steering_definition_is_read_by_its_own_layout(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    definition = (bf.MSG_DIR / "SteeringReport.msg").read_text().replace("float32 speed", "float64 speed")
    bf.write_drive(tmp_path, bf.BagSpec(duration_s=2.0, steering_definition=definition))
    fast = signals_of(tmp_path, monkeypatch, fast=True, batch=4096)
    assert_same(fast, signals_of(tmp_path, monkeypatch, fast=False, batch=4096))
