import numpy as np
import pytest

from karnet_data.errors import ConfigError
from karnet_data.records import Stream
from karnet_data.stages.align import (
    MISSING_NS,
    AlignConfig,
    AlignMethod,
    SignalAlign,
    align_drive,
    align_stream,
    monotonic_keep,
    sort_and_dedupe,
)

MS = 1_000_000


def ramp(t_ns: np.ndarray, name: str = "x") -> Stream:
    """A signal equal to its own time in seconds: interpolation errors are then easy to read."""
    return Stream(name, t_ns.astype(np.int64), (t_ns / 1e9)[:, None].astype(np.float64), ("v",))


def test_linear_alignment_recovers_a_known_offset() -> None:
    samples = np.arange(0, 2000 * MS, 20 * MS)  # 50 Hz
    frames = np.arange(100 * MS, 1900 * MS, 50 * MS) + 7 * MS  # 20 Hz, 7 ms after a sample
    aligned = align_stream(frames, ramp(samples), SignalAlign(method=AlignMethod.LINEAR, tolerance_ms=30))
    np.testing.assert_allclose(aligned.values[:, 0], frames / 1e9, atol=1e-12)
    assert aligned.valid.all()


def test_nearest_alignment_reports_the_offset_as_staleness() -> None:
    samples = np.arange(0, 1000 * MS, 10 * MS)
    frames = samples[10:-10:5] + 3 * MS
    aligned = align_stream(frames, ramp(samples), SignalAlign(method=AlignMethod.NEAREST, tolerance_ms=5))
    assert (aligned.staleness_ns == 3 * MS).all()
    np.testing.assert_allclose(aligned.values[:, 0], (frames - 3 * MS) / 1e9)


def test_previous_alignment_never_looks_ahead() -> None:
    samples = np.array([0, 100, 200]) * MS
    frames = np.array([99, 100, 150]) * MS
    aligned = align_stream(frames, ramp(samples), SignalAlign(method=AlignMethod.PREVIOUS, tolerance_ms=80))
    np.testing.assert_allclose(aligned.values[:, 0], [np.nan, 0.1, 0.1])  # 99 ms > 80 ms: null
    assert aligned.staleness_ns.tolist() == [99 * MS, 0, 50 * MS]
    assert aligned.valid.tolist() == [False, True, True]


def test_alignment_drops_frames_staler_than_tolerance_and_never_fills_zero() -> None:
    samples = np.concatenate([np.arange(0, 500, 10), np.arange(900, 1500, 10)]) * MS  # a 400 ms hole
    frames = np.arange(0, 1500, 50) * MS
    config = AlignConfig(steering=SignalAlign(method=AlignMethod.LINEAR, tolerance_ms=100))
    result = align_drive(frames, {"steering": ramp(samples, "steering")}, config)
    hole = (frames > 500 * MS) & (frames < 900 * MS)
    steering = result.signals["steering"]
    assert not steering.valid[hole].any()
    assert np.isnan(steering.values[hole]).all()
    assert result.dropped["steering"] == int(hole.sum()) + 1  # + the frame past the last sample
    # imu, accel and speed streams are absent here: every frame is dropped for them, none zero-filled.
    assert not result.keep.any()
    assert result.dropped["imu"] == len(frames)


def test_optional_signal_is_null_not_dropped() -> None:
    frames = np.arange(0, 3000, 50) * MS
    fixes = np.array([0, 1000]) * MS  # then the GNSS stops
    gnss = Stream("gnss", fixes, np.array([[37.0, -122.0, 5.0], [37.0, -122.0, 5.0]]), ("lat", "lon", "alt"))
    result = align_drive(frames, {"gnss": gnss}, AlignConfig())
    assert "gnss" not in result.dropped
    assert result.null["gnss"] == int(np.sum(frames > 2500 * MS))
    assert (result.signals["gnss"].staleness_ns[frames > 2500 * MS] > 1500 * MS).all()


def test_linear_alignment_does_not_extrapolate() -> None:
    samples = np.array([100, 200]) * MS
    aligned = align_stream(
        np.array([50, 200, 250]) * MS, ramp(samples), SignalAlign(method=AlignMethod.LINEAR, tolerance_ms=500)
    )
    assert aligned.valid.tolist() == [False, True, False]
    assert aligned.staleness_ns[0] == MISSING_NS


def test_sort_and_dedupe_counts_repairs() -> None:
    stream = ramp(np.array([0, 20, 10, 10, 30]) * MS)
    clean, counts = sort_and_dedupe(stream)
    assert clean.t_ns.tolist() == [0, 10 * MS, 20 * MS, 30 * MS]
    assert counts == {"x_nonmonotonic": 1, "x_duplicate": 1}


def test_monotonic_keep_drops_repeats_and_rewinds() -> None:
    assert monotonic_keep(np.array([0, 5, 5, 3, 6, 10])).tolist() == [True, True, False, False, True, True]


def test_tolerance_must_be_positive() -> None:
    with pytest.raises(ConfigError, match="tolerance must be > 0"):
        SignalAlign(method=AlignMethod.NEAREST, tolerance_ms=0)
