"""From the samples of one drive to its `DriveSignals`: stamps, unit conversions, derived accel.

Pure: no bag is read here. Each stream's stamps are chosen and cleaned (`stamps`), steering is
turned from the steering-wheel angle into the road-wheel angle, IMU axes are remapped when the map
says so, implausible GNSS fixes are dropped (`stages.plausible`), and without an accel stream the
longitudinal acceleration is derived from speed when the map allows it. Counts and notes say what was dropped and where each stream came from.
"""

from __future__ import annotations

import logging

import numpy as np

from karnet_data.records import ACCEL_COLUMNS, DriveSignals, FloatArray, Int64Array, StampSource, Stream
from karnet_data.sources.rosbag.samples import Samples
from karnet_data.sources.rosbag.stamps import CameraPlan, choose_stamps, clean_stream, nonzero_counts
from karnet_data.sources.rosbag.topic_map import STREAM_COLUMNS, STREAM_NAMES, MapOptions, TopicMap
from karnet_data.stages.ekf import gnss_gaps, gyro_reads_zero
from karnet_data.stages.plausible import plausible_fixes

log = logging.getLogger(__name__)


def drive_signals(
    topic_map: TopicMap, plan: CameraPlan | None, camera_swap: str | None, samples: dict[str, Samples]
) -> DriveSignals:
    """The drive's signals, with the camera stamps of `plan` (None: a drive without a camera)."""
    opts = topic_map.options
    counts: dict[str, int] = {}
    notes: dict[str, str] = {}
    if plan is not None:
        counts.update(plan.counts)
        notes["camera_topic"] = plan.topic
        if camera_swap:
            notes["camera_swap"] = camera_swap
    streams: dict[str, Stream] = {}
    for name, s in samples.items():
        stream, c = _build_stream(topic_map, name, s)
        counts.update(c)
        notes[f"{name}_topic"] = s.topic
        if stream.stamp_source == StampSource.RECEIVE:
            notes[f"{name}_stamp_source"] = "receive"
        streams[name] = stream
    _finish_accel(opts, streams, samples, counts, notes)
    if "gnss" in streams:
        streams["gnss"], dropped = plausible_fixes(streams["gnss"])  # before anything reads a fix
        counts.update(dropped)
        counts.update(_gnss_gaps(streams["gnss"], opts.gnss_max_gap_s, notes))
    if "imu" in streams:
        _imu_warnings(streams["imu"], notes)
    for name in STREAM_NAMES:
        if name not in streams:
            notes.setdefault(f"{name}_topic", "absent")
    return DriveSignals(
        camera_t_ns=plan.t_ns if plan else np.zeros(0, np.int64),
        camera_stamp_source=plan.source if plan else StampSource.HEADER,
        streams=streams,
        notes=notes,
        counts=counts,
    )


def _build_stream(topic_map: TopicMap, name: str, s: Samples) -> tuple[Stream, dict[str, int]]:
    opts = topic_map.options
    spec = topic_map.streams[name]
    header, receive, values = s.arrays(len(STREAM_COLUMNS[name]))
    choice = choose_stamps(name, header, receive, spec.clock, opts.max_stamp_offset_s)
    values = _convert(opts, name, values[choice.valid])
    stream, counts = clean_stream(name, choice.t_ns[choice.valid], values, choice.source)
    extra = {
        f"{name}_undecodable": s.skipped,
        f"{name}_no_fix": s.no_fix,
        f"{name}_orientation_unknown": s.orientation_unknown,
    }
    return stream, {**choice.counts, **counts, **nonzero_counts(extra)}


def _convert(opts: MapOptions, name: str, values: FloatArray) -> FloatArray:
    if name == "steering":
        return values * (opts.steering_sign / opts.steering_ratio)
    if name == "imu" and opts.imu_axes != ("x", "y", "z"):
        return _remap_axes(values, opts.imu_axes)
    return values


def _remap_axes(values: FloatArray, axes: tuple[str, str, str]) -> FloatArray:
    """IMU rows in the vehicle's axes: `axes` names, per vehicle axis, the signed sensor axis."""
    out = values.copy()
    for block in (0, 3):  # specific force, then angular rate
        for i, axis in enumerate(axes):
            sign = -1.0 if axis.startswith("-") else 1.0
            out[:, block + i] = sign * values[:, block + "xyz".index(axis[-1])]
    return out


def _finish_accel(
    opts: MapOptions,
    streams: dict[str, Stream],
    samples: dict[str, Samples],
    counts: dict[str, int],
    notes: dict[str, str],
) -> None:
    if "accel" in streams:
        s = samples["accel"]
        notes["accel_source"] = f"{s.topic} {s.fields['accel_mps2']}"
        return
    speed = streams.get("speed")
    if not opts.accel_from_speed or speed is None or len(speed) < 3:
        return
    accel = smoothed_derivative(speed.t_ns, speed.column("speed_mps"), opts.accel_window_s)
    ok = np.isfinite(accel)
    streams["accel"] = Stream(
        name="accel",
        t_ns=speed.t_ns[ok],
        values=accel[ok, None],
        columns=ACCEL_COLUMNS,
        stamp_source=speed.stamp_source,
    )
    if not ok.all():
        counts["accel_nan_dropped"] = int(np.count_nonzero(~ok))
    s = samples["speed"]
    notes["accel_source"] = (
        f"derivative of {s.topic} {s.fields['speed_mps']} (local linear fit over {opts.accel_window_s:g} s)"
    )
    notes["accel_topic"] = "derived"


def smoothed_derivative(t_ns: Int64Array, values: FloatArray, window_s: float) -> FloatArray:
    """Slope of the least-squares line through the samples within ±window_s/2 of each sample.

    Works on irregular stamps; NaN where fewer than 3 samples fall in the window.
    """
    t = (t_ns - t_ns[0]).astype(np.float64) / 1e9 if len(t_ns) else np.zeros(0)
    lo = np.searchsorted(t, t - window_s / 2, side="left")
    hi = np.searchsorted(t, t + window_s / 2, side="right")

    def window_sum(x: FloatArray) -> FloatArray:
        cum = np.concatenate(([0.0], np.cumsum(x)))
        return cum[hi] - cum[lo]

    tc = t - (t[0] if len(t) else 0.0)
    n = (hi - lo).astype(np.float64)
    st, sv = window_sum(tc), window_sum(values)
    var = window_sum(tc * tc) - st * st / np.maximum(n, 1)
    cov = window_sum(tc * values) - st * sv / np.maximum(n, 1)
    ok = (n >= 3) & (var > 1e-12)
    return np.where(ok, cov / np.where(ok, var, 1.0), np.nan)


# The GNSS-gap and zero-gyro checks, as they were in the drive; the EKF stage is to own them.
def _gnss_gaps(gnss: Stream, max_gap_s: float, notes: dict[str, str]) -> dict[str, int]:
    if len(gnss) < 2:
        return {}
    n, longest_s = gnss_gaps(gnss.t_ns, max_gap_s)
    notes["gnss_longest_gap_s"] = f"{longest_s:.3f}"
    return {"gnss_gap": n} if n else {}


def _imu_warnings(imu: Stream, notes: dict[str, str]) -> None:
    if gyro_reads_zero(imu):
        notes["imu_warning"] = "angular velocity identically zero"
        log.warning("IMU %s: angular velocity is identically zero", notes.get("imu_topic", ""))
