"""Offline error-state EKF over one drive: the IMU predicts, GNSS position corrects. The filter
itself is `online.OnlineEkf`; this module feeds it a recorded drive in event order.

Frames and state: see `karnet_data.stages.ekf.filter`.

Timeline. The filter runs once per drive, in time order, over the merged IMU / GNSS / frame events;
at equal stamps IMU comes first, then GNSS, then the frame, so a frame sees everything up to and
including its stamp. Each IMU sample is held (zero-order) until the next one. Every IMU or GNSS
event first propagates the filter from the previous one with the held sample over the real dt
(from int64 ns differences, never float seconds since the epoch), then
- an IMU event takes the new sample (with attitude="imu_orientation", also its orientation);
- a GNSS event applies the position update (a fix between two IMU samples splits that step).
A frame event only observes: it records the state propagated to the frame stamp (`corrected`) and
that state propagated further to the next frame stamp with the same held sample (`predicted`:
causal, no future data). Frames never split the filter's steps, so the camera clock cannot change
the filter.

Initialisation: see `initialise`. Frames before the initialising fix get NaN rows in both outputs;
the pipeline drops them and counts them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from karnet_data.records import FloatArray, Int64Array, Stream
from karnet_data.stages import geo
from karnet_data.stages.ekf.checks import check_inputs, gnss_gaps
from karnet_data.stages.ekf.config import NS_PER_S, EkfConfig
from karnet_data.stages.ekf.initial import imu_quaternions, initialise
from karnet_data.stages.ekf.online import OnlineEkf

logger = logging.getLogger(__name__)

_IMU, _GNSS, _SPEED, _FRAME = 0, 1, 2, 3  # event kinds, in their order at equal stamps


@dataclass(frozen=True)
class EkfResult:
    """Per-frame filter output and the drive's GNSS summary."""

    corrected: FloatArray  # (N, 4) [east_m, north_m, v_east_mps, v_north_mps]; NaN before init
    predicted: FloatArray  # (N, 4) corrected[k] propagated to frame k+1 (last: median interval)
    origin_lla: tuple[float, float, float]  # the first GNSS fix: the ENU origin
    fixes_used: int  # the initialising pair plus every fix applied as an update
    gnss_gaps: int  # fix-to-fix intervals longer than config.gnss_gap_s, whole stream
    longest_gnss_gap_s: float
    fix_residual_rms_m: float  # horizontal, posterior at each update fix; 0.0 without updates


def run_ekf(
    imu: Stream, gnss: Stream, frame_t_ns: Int64Array, config: EkfConfig, speed: Stream | None = None
) -> EkfResult:
    """Filter one drive offline and sample its state at the camera frames (module docstring).

    `speed` (column speed_mps), when given and `config.speed_sigma_mps` is set, is fused too.
    """
    frame_t_ns = np.asarray(frame_t_ns)
    check_inputs(imu, gnss, frame_t_ns, config)
    origin = (float(gnss.values[0, 0]), float(gnss.values[0, 1]), float(gnss.values[0, 2]))
    fixes = geo.geodetic_to_enu(gnss.values[:, 0], gnss.values[:, 1], gnss.values[:, 2], origin)
    imu_q = imu_quaternions(imu, config) if config.attitude == "imu_orientation" else None
    corrected = np.full((len(frame_t_ns), 4), np.nan)
    predicted = np.full((len(frame_t_ns), 4), np.nan)
    if speed is None or config.speed_sigma_mps is None:
        speed = Stream("speed", np.zeros(0, np.int64), np.zeros((0, 1)), ("speed_mps",))
    residuals = _filter(imu, imu_q, gnss.t_ns, fixes, speed, frame_t_ns, origin, config, corrected, predicted)
    gaps, longest_s = gnss_gaps(gnss.t_ns, config.gnss_gap_s)
    result = EkfResult(
        corrected=corrected,
        predicted=predicted,
        origin_lla=origin,
        fixes_used=2 + len(residuals),
        gnss_gaps=gaps,
        longest_gnss_gap_s=longest_s,
        fix_residual_rms_m=float(np.sqrt(np.mean(np.square(residuals)))) if residuals else 0.0,
    )
    _log_summary(imu, gnss, frame_t_ns, result, config)
    return result


def _filter(
    imu: Stream,
    imu_q: FloatArray | None,
    gnss_t_ns: Int64Array,
    fixes: FloatArray,
    speed: Stream,
    frame_t_ns: Int64Array,
    origin: tuple[float, float, float],
    config: EkfConfig,
    corrected: FloatArray,
    predicted: FloatArray,
) -> list[float]:
    """Feed every sample to one `OnlineEkf` in event order; fills `corrected` and `predicted` in
    place (frames before the start stay NaN); returns the update residuals."""
    ekf = OnlineEkf(config, origin)
    f_all, w_all, speeds = imu.values[:, 0:3], imu.values[:, 3:6], speed.values[:, 0]
    next_dt_s = _frame_intervals_s(frame_t_ns)
    for t, kind, k in zip(*_events(imu.t_ns, gnss_t_ns, speed.t_ns, frame_t_ns), strict=True):
        if kind == _IMU:
            ekf.imu_sample(t, f_all[k], w_all[k], None if imu_q is None else imu_q[k])
        elif kind == _GNSS:
            ekf.gnss_enu(t, fixes[k])
        elif kind == _SPEED:
            ekf.speed(t, float(speeds[k]))
        else:
            state = ekf.state_at(t, next_dt_s[k])
            if state is not None:
                corrected[k], predicted[k] = state
    if not ekf.started:
        initialise(imu, imu_q, gnss_t_ns, fixes, config)  # raises the error that says why
    return ekf.residuals


def _events(
    imu_t_ns: Int64Array, gnss_t_ns: Int64Array, speed_t_ns: Int64Array, frame_t_ns: Int64Array
) -> tuple[list[int], list[int], list[int]]:
    """Stamps, kinds and indices of every IMU, GNSS, speed and frame event, sorted by (stamp, kind)."""
    streams = [(imu_t_ns, _IMU), (gnss_t_ns, _GNSS), (speed_t_ns, _SPEED), (frame_t_ns, _FRAME)]
    t = np.concatenate([t_ns for t_ns, _ in streams])
    kind = np.repeat([k for _, k in streams], [len(t_ns) for t_ns, _ in streams])
    index = np.concatenate([np.arange(len(t_ns)) for t_ns, _ in streams])
    order = np.lexsort((kind, t))
    return t[order].tolist(), kind[order].tolist(), index[order].tolist()


def _frame_intervals_s(frame_t_ns: Int64Array) -> list[float]:
    """Interval to the next frame in s; the last frame gets the median (0.0 for a single frame)."""
    if len(frame_t_ns) < 2:
        return [0.0] * len(frame_t_ns)
    dt_ns = np.diff(frame_t_ns)
    intervals: list[float] = (np.append(dt_ns, np.median(dt_ns)) / NS_PER_S).tolist()
    return intervals


def _log_summary(
    imu: Stream, gnss: Stream, frame_t_ns: Int64Array, result: EkfResult, config: EkfConfig
) -> None:
    logger.info(
        "EKF (%s): %d IMU samples, %d of %d fixes used, %d frame(s) before initialisation, "
        "fix residual RMS %.2f m, %d GNSS gap(s) over %.1f s (longest %.1f s)",
        config.attitude,
        len(imu),
        result.fixes_used,
        len(gnss),
        int(np.isnan(result.corrected[:, 0]).sum()),
        result.fix_residual_rms_m,
        result.gnss_gaps,
        config.gnss_gap_s,
        result.longest_gnss_gap_s,
    )
    if len(frame_t_ns) == 0:
        return
    for name, t_ns in ((imu.name, imu.t_ns), (gnss.name, gnss.t_ns)):
        beyond_s = (int(frame_t_ns[-1]) - int(t_ns[-1])) / NS_PER_S
        if beyond_s > config.gnss_gap_s:
            logger.warning(
                "the last frame is %.1f s after the last %s sample: those frames are dead reckoning",
                beyond_s,
                name,
            )
