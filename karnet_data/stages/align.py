"""Align every signal to the front-camera stamps.

One row per camera frame. Each signal is sampled by its own method (nearest, linear interpolation, or
the previous sample) within a tolerance; the distance to the sample(s) used is kept as staleness. A frame
whose required signal is missing or too stale is dropped and counted; optional signals become null.
Nothing is ever filled with zero.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from karnet_data.errors import ConfigError
from karnet_data.records import FloatArray, Int64Array, Stream

BoolArray = npt.NDArray[np.bool_]
MISSING_NS = np.iinfo(np.int64).max  # staleness of a frame with no usable sample


class AlignMethod(enum.StrEnum):
    NEAREST = "nearest"
    LINEAR = "linear"
    PREVIOUS = "previous"


@dataclass(frozen=True, kw_only=True)
class SignalAlign:
    method: AlignMethod
    tolerance_ms: float
    required: bool = True

    def __post_init__(self) -> None:
        if not self.tolerance_ms > 0:
            raise ConfigError(f"alignment tolerance must be > 0 ms, got {self.tolerance_ms}")

    @property
    def tolerance_ns(self) -> int:
        return round(self.tolerance_ms * 1e6)


@dataclass(frozen=True, kw_only=True)
class AlignConfig:
    """Per-signal alignment. What a frame's columns mean:

    - imu, gnss, speed: measurements of the car, inputs of its state: the newest sample at or before the
      frame (`previous`), never one stamped after it (a sample is stamped at the end of what it measures).
      GNSS (1 Hz) is optional: the EKF carries the state between fixes.
    - steering, accel: the driver's action, the label a model predicts (never an input): interpolated at
      the frame stamp (`linear`).
    """

    imu: SignalAlign = SignalAlign(method=AlignMethod.PREVIOUS, tolerance_ms=25.0)
    gnss: SignalAlign = SignalAlign(method=AlignMethod.PREVIOUS, tolerance_ms=1500.0, required=False)
    steering: SignalAlign = SignalAlign(method=AlignMethod.LINEAR, tolerance_ms=100.0)
    accel: SignalAlign = SignalAlign(method=AlignMethod.LINEAR, tolerance_ms=100.0)
    speed: SignalAlign = SignalAlign(method=AlignMethod.PREVIOUS, tolerance_ms=100.0)

    def spec(self, signal: str) -> SignalAlign:
        spec: SignalAlign = getattr(self, signal)
        return spec


@dataclass(frozen=True)
class Aligned:
    """One signal on the camera clock: NaN values and MISSING_NS staleness where no sample fits."""

    values: FloatArray  # (N, K)
    staleness_ns: Int64Array  # (N,)
    valid: BoolArray  # (N,) within tolerance


def monotonic_keep(t_ns: Int64Array) -> BoolArray:
    """Keep a stamp only if it is later than every stamp before it (drops repeats and rewinds).

    Used for camera frames, which stream and so cannot be reordered.
    """
    if len(t_ns) == 0:
        return np.zeros(0, dtype=bool)
    running_max = np.maximum.accumulate(t_ns)
    keep = np.ones(len(t_ns), dtype=bool)
    keep[1:] = t_ns[1:] > running_max[:-1]
    return keep


def sort_and_dedupe(stream: Stream) -> tuple[Stream, dict[str, int]]:
    """Stable-sort a stream by stamp and keep the first of equal stamps; count both repairs."""
    t = stream.t_ns
    nonmonotonic = int(np.count_nonzero(np.diff(t) < 0)) if len(t) > 1 else 0
    order = np.argsort(t, kind="stable")
    t_sorted = t[order]
    first = np.ones(len(t_sorted), dtype=bool)
    first[1:] = t_sorted[1:] != t_sorted[:-1]
    duplicates = int(np.count_nonzero(~first))
    clean = Stream(
        name=stream.name,
        t_ns=t_sorted[first],
        values=stream.values[order][first],
        columns=stream.columns,
        stamp_source=stream.stamp_source,
    )
    counts = {f"{stream.name}_nonmonotonic": nonmonotonic, f"{stream.name}_duplicate": duplicates}
    return clean, counts


def align_stream(frame_t_ns: Int64Array, stream: Stream, spec: SignalAlign) -> Aligned:
    """Sample `stream` at each frame stamp by `spec.method`, marking samples past the tolerance."""
    n, k = len(frame_t_ns), len(stream.columns)
    if len(stream) == 0:
        return Aligned(np.full((n, k), np.nan), np.full(n, MISSING_NS, np.int64), np.zeros(n, bool))
    t = stream.t_ns
    # Index of the first sample at or after each frame; prev = that minus one.
    nxt = np.searchsorted(t, frame_t_ns, side="left")
    prev = nxt - 1
    has_prev = prev >= 0
    has_next = nxt < len(t)
    prev_c, next_c = np.clip(prev, 0, len(t) - 1), np.clip(nxt, 0, len(t) - 1)
    back_ns = np.where(has_prev, frame_t_ns - t[prev_c], MISSING_NS)
    fwd_ns = np.where(has_next, t[next_c] - frame_t_ns, MISSING_NS)
    if spec.method is AlignMethod.PREVIOUS:
        # A sample exactly at the frame time counts as "previous".
        exact = has_next & (fwd_ns == 0)
        idx = np.where(exact, next_c, prev_c)
        stale = np.where(exact, 0, back_ns)
        values = stream.values[idx]
    elif spec.method is AlignMethod.NEAREST:
        use_next = fwd_ns < back_ns
        idx = np.where(use_next, next_c, prev_c)
        stale = np.minimum(back_ns, fwd_ns)
        values = stream.values[idx]
    else:
        values, stale = _interpolate(frame_t_ns, stream, prev_c, next_c, has_prev & has_next, back_ns, fwd_ns)
    valid = stale <= spec.tolerance_ns
    values = np.where(valid[:, None], values, np.nan)
    return Aligned(values.astype(np.float64), stale.astype(np.int64), valid)


def _interpolate(
    frame_t_ns: Int64Array,
    stream: Stream,
    prev_c: npt.NDArray[np.intp],
    next_c: npt.NDArray[np.intp],
    bracketed: BoolArray,
    back_ns: Int64Array,
    fwd_ns: Int64Array,
) -> tuple[FloatArray, Int64Array]:
    """Linear interpolation between the bracketing samples; staleness is the farther of the two.

    Frames outside the stream's span are not extrapolated: they get MISSING_NS unless a sample sits
    exactly on the frame.
    """
    t = stream.t_ns
    span = (t[next_c] - t[prev_c]).astype(np.float64)
    weight = np.divide(
        (frame_t_ns - t[prev_c]).astype(np.float64), span, out=np.zeros_like(span), where=span > 0
    )
    values = stream.values[prev_c] + weight[:, None] * (stream.values[next_c] - stream.values[prev_c])
    exact = fwd_ns == 0
    values = np.where(exact[:, None], stream.values[next_c], values)
    stale = np.where(bracketed, np.maximum(back_ns, fwd_ns), MISSING_NS)
    return values, np.where(exact, 0, stale)


@dataclass(frozen=True)
class AlignResult:
    keep: BoolArray  # frames with every required signal within tolerance
    signals: dict[str, Aligned]
    dropped: dict[str, int]  # frames dropped because of each required signal (a frame may count twice)
    null: dict[str, int]  # frames where an optional signal is null (kept)


def align_drive(frame_t_ns: Int64Array, streams: dict[str, Stream], config: AlignConfig) -> AlignResult:
    """Align each configured signal present in `streams`; a missing required stream drops everything."""
    keep = np.ones(len(frame_t_ns), dtype=bool)
    signals: dict[str, Aligned] = {}
    dropped: dict[str, int] = {}
    null: dict[str, int] = {}
    for name in ("imu", "gnss", "steering", "accel", "speed"):
        spec = config.spec(name)
        stream = streams.get(name)
        if stream is None:
            stream = Stream(name, np.zeros(0, np.int64), np.zeros((0, 1)), ("missing",))
        aligned = align_stream(frame_t_ns, stream, spec)
        signals[name] = aligned
        if spec.required:
            dropped[name] = int(np.count_nonzero(~aligned.valid))
            keep &= aligned.valid
        else:
            null[name] = int(np.count_nonzero(~aligned.valid))
    return AlignResult(keep=keep, signals=signals, dropped=dropped, null=null)
