"""The EKF state in the vehicle's own frame: `ego_corrected` and `ego_predicted`, 4 values per frame.

Both are `[speed_mps, accel_long_mps2, accel_lat_mps2, yaw_rate_radps]` (schema.EGO_FIELDS): quantities
that do not depend on where the car is or which way it heads, unlike the world-frame `[p, v]`.

Computed frame by frame from what is known at the frame (`EgoTracker.step`, called by
`stages.observe.FrameObserver` for every camera frame of a drive in time order, offline and online
alike): the EKF's corrected and predicted `[east, north, v_east, v_north]` at t_k (v^c_k, and v^p_k =
v^c_k propagated with the held IMU sample one camera period P ahead; NaN before the filter starts),
the newest IMU sample at or before t_k (body frame: x forward, y left, z up) and the filter's attitude
yaw. Nothing after t_k enters.

Heading of a velocity: ψ(v) = atan2(v_north, v_east) where |v| >= MIN_SPEED_UPDATE_MPS (0.5 m/s, the
EKF's own limit below which the direction of v is undefined); below it the last defined heading of the
drive is held, and before the first defined one the filter's attitude yaw stands in (causal; never 0).

ego_predicted[k], the predicted step over the camera period P:
    speed    = |v^p_k|
    δψ_k     = wrap(ψ(v^p_k) - ψ(v^c_k))          (ψ(v^p_k) := ψ(v^c_k) where |v^p_k| is below the limit)
    [a_long, a_lat] = R(-(ψ(v^c_k) + δψ_k / 2)) (v^p_k - v^c_k) / P
    yaw rate = δψ_k / P
The velocity change is resolved along the step's mean heading: on a circle at constant speed it is
exactly perpendicular to it, so a_long = 0 and a_lat = 2 |v| sin(δψ/2) / P (= v²/R to O((ωP)²)).
A drive of one frame has P = 0 and no step: its rates are 0.

ego_corrected[k], the state at t_k:
    speed    = |v^c_k|
    a_long, a_lat = the IMU's specific force f_x, f_y (no differencing: on a level road gravity lies
                    along body z, so these are the horizontal acceleration; a grade adds g sin(pitch))
    yaw rate = the IMU's ω_z where the gyro is usable (EKF attitude "gyro" and a gyro that does not read
               0); else the velocity heading's rate wrap(ψ(v^c_k) - ψ(v^c_{k-1})) / (t_k - t_{k-1}),
               and for a frame without a previous state (the first after the filter started) the
               predicted step's yaw rate (causal; never a silent 0).
"""

from __future__ import annotations

import math

import numpy as np

from karnet_data.records import FloatArray, Int64Array
from karnet_data.stages.ekf import MIN_SPEED_UPDATE_MPS, NS_PER_S

EGO_SIZE = 4  # [speed_mps, accel_long_mps2, accel_lat_mps2, yaw_rate_radps]


def wrap_rad(angle: float) -> float:
    """An angle into [-π, π)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def frame_period_s(t_ns: Int64Array) -> float:
    """A drive's camera period P: the median interval between its frames (0.0 for a single frame)."""
    if len(t_ns) < 2:
        return 0.0
    return float(np.median(np.diff(np.asarray(t_ns, np.int64)).astype(np.float64))) / NS_PER_S


def _heading(v_east: float, v_north: float) -> float | None:
    """ψ(v), or None where the speed is below the limit (or NaN)."""
    return math.atan2(v_north, v_east) if math.hypot(v_east, v_north) >= MIN_SPEED_UPDATE_MPS else None


class EgoTracker:
    """One drive's vehicle-frame states, frame by frame in time order (module docstring)."""

    def __init__(self, *, gyro_usable: bool, period_s: float) -> None:
        self.gyro_usable = gyro_usable
        self.period_s = period_s
        self._held: float | None = None  # the last defined velocity heading
        self._previous: tuple[int, float] | None = None  # (t_ns, ψ) of the previous frame with a state

    def step(
        self,
        t_ns: int,
        corrected: FloatArray,
        predicted: FloatArray,
        imu: FloatArray,
        attitude_yaw_rad: float,
    ) -> tuple[FloatArray, FloatArray]:
        """(ego_corrected, ego_predicted) of the frame at t_ns; NaN rows where the EKF has no state.

        `imu`: the newest `[f_x, f_y, f_z, ω_x, ω_y, ω_z]` at or before t_ns; `attitude_yaw_rad`: the
        filter's yaw, the heading before the velocity ever defined one.
        """
        if not (np.isfinite(corrected).all() and np.isfinite(predicted).all()):
            nan = np.full(EGO_SIZE, np.nan)
            return nan, nan.copy()
        psi_c = self._velocity_heading(corrected, attitude_yaw_rad)
        psi_p = _heading(float(predicted[2]), float(predicted[3]))
        dpsi = wrap_rad((psi_c if psi_p is None else psi_p) - psi_c)
        per_s = 1.0 / self.period_s if self.period_s > 0 else 0.0  # no step: rates 0
        mean = psi_c + dpsi / 2
        dv_e, dv_n = float(predicted[2] - corrected[2]), float(predicted[3] - corrected[3])
        a_long = (math.cos(mean) * dv_e + math.sin(mean) * dv_n) * per_s
        a_lat = (-math.sin(mean) * dv_e + math.cos(mean) * dv_n) * per_s
        ego_p = np.array([math.hypot(predicted[2], predicted[3]), a_long, a_lat, dpsi * per_s])
        yaw = float(imu[5]) if self.gyro_usable else self._heading_rate(t_ns, psi_c, float(ego_p[3]))
        ego_c = np.array([math.hypot(corrected[2], corrected[3]), float(imu[0]), float(imu[1]), yaw])
        self._previous = (t_ns, psi_c)
        return ego_c, ego_p

    def _velocity_heading(self, corrected: FloatArray, attitude_yaw_rad: float) -> float:
        psi = _heading(float(corrected[2]), float(corrected[3]))
        if psi is not None:
            self._held = psi
            return psi
        return self._held if self._held is not None else attitude_yaw_rad

    def _heading_rate(self, t_ns: int, psi_c: float, first_radps: float) -> float:
        """Backward rate of the velocity heading; `first_radps` without a previous state."""
        if self._previous is None or t_ns <= self._previous[0]:
            return first_radps
        t_prev, psi_prev = self._previous
        return wrap_rad(psi_c - psi_prev) / ((t_ns - t_prev) / NS_PER_S)


def ego_states(
    t_ns: Int64Array,
    corrected: FloatArray,
    predicted: FloatArray,
    imu: FloatArray,
    *,
    gyro_usable: bool,
    period_s: float,
    attitude_yaw_rad: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """`EgoTracker` over the (N, 4) EKF rows and (N, 6) IMU samples of one drive's frames, in time order
    (for tests and tools; a drive goes through `stages.observe`). `attitude_yaw_rad` (N,): the filter's
    yaw per frame (default 0)."""
    tracker = EgoTracker(gyro_usable=gyro_usable, period_s=period_s)
    yaw = np.zeros(len(t_ns)) if attitude_yaw_rad is None else attitude_yaw_rad
    pairs = [
        tracker.step(int(t_ns[k]), corrected[k], predicted[k], imu[k], float(yaw[k]))
        for k in range(len(t_ns))
    ]
    if not pairs:
        return np.zeros((0, EGO_SIZE)), np.zeros((0, EGO_SIZE))
    return np.array([c for c, _ in pairs]), np.array([p for _, p in pairs])
