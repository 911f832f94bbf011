"""The EKF state in the vehicle's own frame: `ego_corrected` and `ego_predicted`, 4 values per frame.

Both are `[speed_mps, accel_long_mps2, accel_lat_mps2, yaw_rate_radps]` (schema.EGO_FIELDS): quantities
that do not depend on where the car is or which way it heads, unlike the world-frame `[p, v]`.

Inputs, per camera frame k of one drive (stamps t_k): the EKF's corrected and predicted
`[east, north, v_east, v_north]` (`EkfResult`: v^c_k, and v^p_k = v^c_k propagated with the held IMU
sample to the next frame stamp t_{k+1}; NaN rows before the filter initialised), and the IMU sample
aligned to the frame (body frame: x forward, y left, z up). `EkfResult` holds no attitude, so
everything in the vehicle frame comes from the IMU's own axes or from the direction of v.

Heading of a velocity: ψ(v) = atan2(v_north, v_east) where |v| >= MIN_SPEED_UPDATE_MPS (0.5 m/s, the
EKF's own limit below which the direction of v is undefined); below it the last defined heading is held
(before the first defined one: that first one; a drive that never moves: 0).

ego_predicted[k], the predicted step from t_k to t_{k+1} (Δt_k = t_{k+1} - t_k; the last frame takes
the median interval, as the EKF does):
    speed    = |v^p_k|
    δψ_k     = wrap(ψ(v^p_k) - ψ(v^c_k))          (ψ(v^p_k) := ψ(v^c_k) where |v^p_k| is below the limit)
    [a_long, a_lat] = R(-(ψ(v^c_k) + δψ_k / 2)) (v^p_k - v^c_k) / Δt_k
    yaw rate = δψ_k / Δt_k
The velocity change is resolved along the step's mean heading: on a circle at constant speed it is
exactly perpendicular to it, so a_long = 0 and a_lat = 2 |v| sin(δψ/2) / Δt (= v²/R to O((ωΔt)²)).
No frame needs an earlier one, so the first frame of a drive is not special. A one-frame drive has
Δt = 0 and no step: its rates are 0.

ego_corrected[k], the state at t_k:
    speed    = |v^c_k|
    a_long, a_lat = IMU specific force f_x, f_y at the frame (no differencing: on a level road gravity
                    lies along body z, so these are the horizontal acceleration; a road grade adds
                    g sin(pitch) to f_x)
    yaw rate = IMU ω_z where the gyro is usable (EKF attitude "gyro" and a gyro that does not read 0);
               else the velocity heading's rate wrap(ψ(v^c_k) - ψ(v^c_{k-1})) / (t_k - t_{k-1}),
               and for a frame without a defined previous state (the first after initialisation)
               the predicted step's yaw rate of that frame (causal; never a silent 0).
"""

from __future__ import annotations

import numpy as np

from karnet_data.records import FloatArray, Int64Array
from karnet_data.stages.ekf import MIN_SPEED_UPDATE_MPS, NS_PER_S

_V = slice(2, 4)  # v_east, v_north in an EKF output row


def wrap_rad(angle: FloatArray) -> FloatArray:
    """Angles into [-π, π)."""
    wrapped: FloatArray = (angle + np.pi) % (2 * np.pi) - np.pi
    return wrapped


def frame_intervals_s(t_ns: Int64Array) -> FloatArray:
    """Interval to the next frame in s; the last frame gets the median (0.0 for a single frame),
    the same rule as the EKF's predicted state."""
    if len(t_ns) < 2:
        return np.zeros(len(t_ns))
    dt_ns = np.diff(t_ns)
    intervals: FloatArray = np.append(dt_ns, np.median(dt_ns)) / NS_PER_S
    return intervals


def velocity_heading_rad(
    v: FloatArray, fallback_rad: FloatArray | None = None, min_speed_mps: float = MIN_SPEED_UPDATE_MPS
) -> FloatArray:
    """ψ = atan2(v_north, v_east) of each (N, 2) row; where |v| < min_speed_mps (or NaN) the
    `fallback_rad` of that row, or without one the last defined heading (module docstring)."""
    speed = np.hypot(v[:, 0], v[:, 1])
    defined = speed >= min_speed_mps  # False for NaN rows too
    heading = np.arctan2(v[:, 1], v[:, 0])
    if fallback_rad is not None:
        return np.where(defined, heading, fallback_rad)
    if not defined.any():
        return np.zeros(len(v))
    last = np.maximum.accumulate(np.where(defined, np.arange(len(v)), -1))
    last[last < 0] = int(np.argmax(defined))
    held: FloatArray = heading[last]
    return held


def ego_predicted(corrected: FloatArray, predicted: FloatArray, dt_s: FloatArray) -> FloatArray:
    """(N, 4) predicted step of each frame, from (N, 4) EKF rows and the interval to the next frame."""
    v_c, v_p = corrected[:, _V], predicted[:, _V]
    psi_c = velocity_heading_rad(v_c)
    dpsi = wrap_rad(velocity_heading_rad(v_p, fallback_rad=psi_c) - psi_c)
    mean_heading = psi_c + dpsi / 2
    cos, sin = np.cos(mean_heading), np.sin(mean_heading)
    dv = v_p - v_c
    step = dt_s > 0
    per_s = np.divide(1.0, dt_s, out=np.zeros_like(dt_s), where=step)  # no step: rates 0
    a_long = (cos * dv[:, 0] + sin * dv[:, 1]) * per_s
    a_lat = (-sin * dv[:, 0] + cos * dv[:, 1]) * per_s
    out = np.column_stack([np.hypot(v_p[:, 0], v_p[:, 1]), a_long, a_lat, dpsi * per_s])
    out[~np.isfinite((corrected + predicted).sum(axis=1))] = np.nan  # no state: no step (held ψ aside)
    return out


def velocity_yaw_rate_radps(t_ns: Int64Array, corrected: FloatArray, first_radps: FloatArray) -> FloatArray:
    """Backward rate of the corrected velocity's heading; `first_radps` where the previous frame has
    no state (the first frame, or the first after initialisation)."""
    psi = velocity_heading_rad(corrected[:, _V])
    defined = np.isfinite(corrected.sum(axis=1))  # a row with any NaN sums to NaN
    rate = first_radps.copy()
    if len(t_ns) < 2:
        return rate
    dt_s = np.diff(t_ns) / NS_PER_S
    both = defined[1:] & defined[:-1] & (dt_s > 0)
    backward = wrap_rad(np.diff(psi)) / np.where(both, dt_s, 1.0)
    rate[1:] = np.where(both, backward, first_radps[1:])
    return rate


def ego_states(
    t_ns: Int64Array,
    corrected: FloatArray,
    predicted: FloatArray,
    imu: FloatArray,
    *,
    gyro_usable: bool,
) -> tuple[FloatArray, FloatArray]:
    """(ego_corrected, ego_predicted), each (N, 4), for every camera frame of one drive in time order.

    `corrected`/`predicted` are the EKF's (N, 4) rows (NaN before initialisation), `imu` the (N, 6)
    aligned `[f_x, f_y, f_z, ω_x, ω_y, ω_z]` in the body frame (its rows may be NaN where the frame is
    dropped by alignment; those rows come out NaN and are dropped with the frame).
    """
    predicted_ego = ego_predicted(corrected, predicted, frame_intervals_s(t_ns))
    yaw = imu[:, 5] if gyro_usable else velocity_yaw_rate_radps(t_ns, corrected, predicted_ego[:, 3])
    speed = np.hypot(corrected[:, 2], corrected[:, 3])
    return np.column_stack([speed, imu[:, 0], imu[:, 1], yaw]), predicted_ego
