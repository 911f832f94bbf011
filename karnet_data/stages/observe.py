"""The state of every camera frame from the samples before it: one builder for ingest and the closed loop.

Causality. A sensor sample is stamped at the end of the interval it measures (an IMU sample of the
motion over [t - dt, t] is stamped t; a fix or a speed report at the instant it measures), and the state
of frame k uses only samples stamped at or before frame k's stamp t_k: at equal stamps the samples come
first (IMU, then GNSS, then speed), then the frame. `FrameObserver` holds one drive's filter
(`ekf.OnlineEkf`) and its vehicle-frame tracker (`ego.EgoTracker`); a car (the closed loop) feeds it
samples as they arrive and asks `frame(t_k)` at each camera frame, and ingest feeds it a recorded drive
in the same order (`observe_drive`). Both are this code, so a recorded drive replayed sample by sample
gives the dataset's state columns.

Per frame (`FrameState`): the EKF's `corrected` state at t_k, its `predicted` state one camera period P
ahead by the motion model with the held IMU sample, and both in the vehicle's frame (`ego`). P is a
property of the camera: the simulator's 1 / camera_hz, a recorded drive's median frame interval
(`ego.frame_period_s`). Before the filter starts every value is NaN (the pipeline drops those frames).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from karnet_data.records import FloatArray, Int64Array, Stream
from karnet_data.stages import geo
from karnet_data.stages.ego import EGO_SIZE, EgoTracker, frame_period_s
from karnet_data.stages.ekf import (
    EkfConfig,
    EkfResult,
    OnlineEkf,
    check_inputs,
    gnss_gaps,
    imu_quaternions,
    initialise,
    log_summary,
)

_IMU, _GNSS, _SPEED, _FRAME = 0, 1, 2, 3  # event kinds, in their order at equal stamps
STATE_SIZE = 4  # [east_m, north_m, v_east_mps, v_north_mps]


@dataclass(frozen=True)
class FrameState:
    """What is known of the car at one camera frame; NaN before the filter starts."""

    corrected: FloatArray  # (4,) EKF [east, north, v_east, v_north] at the frame
    predicted: FloatArray  # (4,) corrected propagated one camera period ahead
    ego_corrected: FloatArray  # (4,) [speed, a_long, a_lat, yaw rate] at the frame
    ego_predicted: FloatArray  # (4,) the predicted step in the vehicle's frame


class FrameObserver:
    """One drive's causal state: feed samples in time order, ask `frame` at each camera stamp."""

    def __init__(
        self,
        config: EkfConfig,
        *,
        period_s: float,
        gyro_usable: bool,
        origin_lla: tuple[float, float, float] | None = None,
    ) -> None:
        self.ekf = OnlineEkf(config, origin_lla)
        self.period_s = period_s
        self._ego = EgoTracker(gyro_usable=gyro_usable, period_s=period_s)
        self._imu = np.full(6, np.nan)  # the newest IMU sample: [f_x, f_y, f_z, ω_x, ω_y, ω_z]

    @property
    def newest_imu(self) -> FloatArray:
        return self._imu.copy()

    def imu(self, t_ns: int, values: FloatArray) -> None:
        """One IMU sample in the stream's columns (IMU_COLUMNS, then the orientation where recorded)."""
        self.ekf.imu(t_ns, values)
        self._imu = np.asarray(values, np.float64)[:6].copy()

    def imu_sample(self, t_ns: int, f_body: FloatArray, w_body: FloatArray, q: FloatArray | None) -> None:
        """A prepared IMU sample (`OnlineEkf.imu_sample`), as `observe_drive` feeds whole streams."""
        self.ekf.imu_sample(t_ns, f_body, w_body, q)
        self._imu = np.concatenate([f_body, w_body]).astype(np.float64)

    def gnss(self, t_ns: int, lla: tuple[float, float, float]) -> None:
        self.ekf.gnss(t_ns, lla)

    def gnss_enu(self, t_ns: int, z_enu_m: FloatArray) -> None:
        self.ekf.gnss_enu(t_ns, z_enu_m)

    def speed(self, t_ns: int, speed_mps: float) -> None:
        self.ekf.speed(t_ns, speed_mps)

    def frame(self, t_ns: int) -> FrameState:
        """The state at a camera frame stamped t_ns, from the samples fed so far."""
        state = self.ekf.state_at(t_ns, self.period_s)
        if state is None:
            nan = np.full(STATE_SIZE, np.nan)
            return FrameState(nan, nan.copy(), np.full(EGO_SIZE, np.nan), np.full(EGO_SIZE, np.nan))
        corrected, predicted = state
        yaw = self.ekf.attitude_yaw_rad()
        ego_c, ego_p = self._ego.step(t_ns, corrected, predicted, self._imu, 0.0 if yaw is None else yaw)
        return FrameState(corrected, predicted, ego_c, ego_p)


@dataclass(frozen=True)
class DriveStates:
    """Every camera frame's state of one drive (`observe_drive`)."""

    ekf: EkfResult  # corrected, predicted and the GNSS summary
    ego_corrected: FloatArray  # (N, 4)
    ego_predicted: FloatArray  # (N, 4)


def observe_drive(
    imu: Stream,
    gnss: Stream,
    frame_t_ns: Int64Array,
    config: EkfConfig,
    *,
    speed: Stream | None = None,
    gyro_usable: bool,
    period_s: float,
) -> DriveStates:
    """A recorded drive through one `FrameObserver` in event order (module docstring).

    `speed` (column speed_mps), when given and `config.speed_sigma_mps` is set, is fused too.
    """
    frame_t_ns = np.asarray(frame_t_ns)
    check_inputs(imu, gnss, frame_t_ns, config)
    origin = (float(gnss.values[0, 0]), float(gnss.values[0, 1]), float(gnss.values[0, 2]))
    fixes = geo.geodetic_to_enu(gnss.values[:, 0], gnss.values[:, 1], gnss.values[:, 2], origin)
    imu_q = imu_quaternions(imu, config) if config.attitude == "imu_orientation" else None
    if speed is None or config.speed_sigma_mps is None:
        speed = Stream("speed", np.zeros(0, np.int64), np.zeros((0, 1)), ("speed_mps",))
    observer = FrameObserver(config, period_s=period_s, gyro_usable=gyro_usable, origin_lla=origin)
    states = _feed(observer, imu, imu_q, gnss.t_ns, fixes, speed, frame_t_ns)
    if not observer.ekf.started:
        initialise(imu, imu_q, gnss.t_ns, fixes, config)  # raises the error that says why
    residuals = observer.ekf.residuals
    gaps, longest_s = gnss_gaps(gnss.t_ns, config.gnss_gap_s)
    result = EkfResult(
        corrected=_stack([s.corrected for s in states], STATE_SIZE),
        predicted=_stack([s.predicted for s in states], STATE_SIZE),
        origin_lla=origin,
        fixes_used=2 + len(residuals),
        gnss_gaps=gaps,
        longest_gnss_gap_s=longest_s,
        fix_residual_rms_m=float(np.sqrt(np.mean(np.square(residuals)))) if residuals else 0.0,
    )
    log_summary(imu, gnss, frame_t_ns, result, config)
    ego_c = _stack([s.ego_corrected for s in states], EGO_SIZE)
    return DriveStates(result, ego_c, _stack([s.ego_predicted for s in states], EGO_SIZE))


def run_ekf(
    imu: Stream, gnss: Stream, frame_t_ns: Int64Array, config: EkfConfig, speed: Stream | None = None
) -> EkfResult:
    """The EKF states of a recorded drive's frames (`observe_drive` without the vehicle frame's use of the
    gyro), the camera period its median frame interval."""
    period = frame_period_s(frame_t_ns)
    return observe_drive(imu, gnss, frame_t_ns, config, speed=speed, gyro_usable=False, period_s=period).ekf


def _feed(
    observer: FrameObserver,
    imu: Stream,
    imu_q: FloatArray | None,
    gnss_t_ns: Int64Array,
    fixes: FloatArray,
    speed: Stream,
    frame_t_ns: Int64Array,
) -> list[FrameState]:
    """Every sample to `observer` in event order; the state of each frame, in frame order."""
    f_all, w_all, speeds = imu.values[:, 0:3], imu.values[:, 3:6], speed.values[:, 0]
    states: list[FrameState] = []
    for t, kind, k in zip(*_events(imu.t_ns, gnss_t_ns, speed.t_ns, frame_t_ns), strict=True):
        if kind == _IMU:
            observer.imu_sample(t, f_all[k], w_all[k], None if imu_q is None else imu_q[k])
        elif kind == _GNSS:
            observer.gnss_enu(t, fixes[k])
        elif kind == _SPEED:
            observer.speed(t, float(speeds[k]))
        else:
            states.append(observer.frame(t))
    return states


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


def _stack(rows: list[FloatArray], size: int) -> FloatArray:
    return np.array(rows, np.float64) if rows else np.zeros((0, size))
