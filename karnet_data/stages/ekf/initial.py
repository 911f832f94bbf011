"""The filter's first state: position and velocity from a chord between two fixes, and the attitude."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from karnet_data.errors import SourceError
from karnet_data.records import FloatArray, Int64Array, Stream
from karnet_data.stages.ekf.config import NS_PER_S, EkfConfig
from karnet_data.stages.ekf.filter import ERROR_DIM
from karnet_data.stages.ekf.rotations import quat_from_yaw


@dataclass(frozen=True)
class Initial:
    """The filter's first state, at the stamp of GNSS fix `fix_index`."""

    fix_index: int
    chord_start_index: int  # the fix the initial velocity is measured from
    x: FloatArray  # (10,)
    P: FloatArray  # (9, 9)


def gnss_covariance(config: EkfConfig) -> FloatArray:
    """V: the (3, 3) ENU covariance of one fix."""
    h, u = config.gnss_sigma_m**2, config.gnss_vertical_sigma_m**2
    return np.diag([h, h, u])


def initialise(
    imu: Stream, imu_q: FloatArray | None, gnss_t_ns: Int64Array, fixes: FloatArray, config: EkfConfig
) -> Initial:
    """The first state, at the first fix j that has
    - an earlier fix i at least `init_baseline_s` before it (i: the latest such fix),
    - an IMU sample at or before it, and,
    - in gyro mode, a chord speed |z_j - z_i| / T of at least `init_min_speed_mps`:

        p = z_j,  v = (z_j - z_i) / T,  T = t_j - t_i                   (causal: no later fix)
        P_pp = V,  P_pv = V / T,  P_vv = 2 V / T² + σ_v0² I              (V: one fix's covariance)

    Attitude, gyro mode: level, heading along the chord (no sideslip, driving forward), stds
    `init_roll_pitch_sigma_rad` and `init_yaw_sigma_rad`. Level rather than tilted by the mean
    specific force, because at the start the car moves: on the synthetic test drive, accelerating
    and turning at 1.3 and 1.4 m/s², the accelerometer's tilt was 0.13 rad off in pitch and 0.14
    rad in roll, while roads rarely tilt more than 0.05 rad. imu_orientation mode: the held
    sample's orientation, std `orientation_sigma_rad`.
    """
    for j in range(1, len(gnss_t_ns)):
        init = start_at(j, imu.t_ns, imu_q, gnss_t_ns, fixes, config)
        if init is not None:
            return init
    raise SourceError(_no_start_message(imu, gnss_t_ns, config))


def start_at(
    j: int,
    imu_t_ns: Int64Array,
    imu_q: FloatArray | None,
    gnss_t_ns: Int64Array,
    fixes: FloatArray,
    config: EkfConfig,
) -> Initial | None:
    """The first state at fix j if fix j meets `initialise`'s conditions, else None. Reads fixes
    up to j and IMU samples up to fix j's stamp only, so the online filter can call it per fix."""
    baseline_ns = round(config.init_baseline_s * NS_PER_S)
    i = int(np.searchsorted(gnss_t_ns, int(gnss_t_ns[j]) - baseline_ns, side="right")) - 1
    if j < 1 or i < 0 or len(imu_t_ns) == 0 or int(gnss_t_ns[j]) < int(imu_t_ns[0]):
        return None
    T_s = (int(gnss_t_ns[j]) - int(gnss_t_ns[i])) / NS_PER_S
    v = (fixes[j] - fixes[i]) / T_s
    if config.attitude == "gyro" and math.hypot(v[0], v[1]) < config.init_min_speed_mps:
        return None
    held = int(np.searchsorted(imu_t_ns, gnss_t_ns[j], side="right")) - 1
    q, att_var = _initial_attitude(imu_q, held, v, config)
    P = np.zeros((ERROR_DIM, ERROR_DIM))
    V = gnss_covariance(config)
    P[0:3, 0:3] = V
    P[0:3, 3:6] = P[3:6, 0:3] = V / T_s
    P[3:6, 3:6] = 2.0 * V / T_s**2 + config.init_velocity_sigma_mps**2 * np.eye(3)
    P[6:9, 6:9] = np.diag(att_var)
    return Initial(fix_index=j, chord_start_index=i, x=np.concatenate([fixes[j], v, q]), P=P)


def _initial_attitude(
    imu_q: FloatArray | None, held: int, v: FloatArray, config: EkfConfig
) -> tuple[FloatArray, FloatArray]:
    if imu_q is not None:
        return imu_q[held], np.full(3, config.orientation_sigma_rad**2)
    rp, yaw = config.init_roll_pitch_sigma_rad**2, config.init_yaw_sigma_rad**2
    return quat_from_yaw(math.atan2(v[1], v[0])), np.array([rp, rp, yaw])


def _no_start_message(imu: Stream, gnss_t_ns: Int64Array, config: EkfConfig) -> str:
    span_s = (int(gnss_t_ns[-1]) - int(gnss_t_ns[0])) / NS_PER_S
    if int(gnss_t_ns[-1]) < int(imu.t_ns[0]):
        return (
            f"every GNSS fix is before the first {imu.name} sample (t_ns={int(imu.t_ns[0])}): the "
            "streams do not overlap; check their clocks (header stamp or receive time)"
        )
    if span_s < config.init_baseline_s:
        return (
            f"the GNSS fixes span {span_s:.3f} s, less than EkfConfig.init_baseline_s="
            f"{config.init_baseline_s}: too short for an initial velocity; lower init_baseline_s "
            "or leave this drive out"
        )
    return (
        f"the car never moved faster than EkfConfig.init_min_speed_mps={config.init_min_speed_mps}"
        " between fixes, so gyro mode cannot take its heading from the GNSS track; use "
        "attitude='imu_orientation', lower init_min_speed_mps, or leave this drive out"
    )


def imu_quaternions(imu: Stream, config: EkfConfig) -> FloatArray:
    """(N, 4) body-to-ENU (w, x, y, z) from the message orientation (qx, qy, qz, qw)."""
    xyzw = imu.values[:, 6:10]
    norm = np.linalg.norm(xyzw, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > 0.1)
    if len(bad):
        raise SourceError(
            f"{imu.name} orientation is not a unit quaternion in {len(bad)} sample(s), first at "
            f"sample {int(bad[0])} (norm {norm[bad[0]]:.3g}): the IMU gives no orientation there; "
            "use attitude='gyro' or drop those samples"
        )
    w, x, y, z = (xyzw[:, i] / norm for i in (3, 0, 1, 2))
    if config.orientation_frame == "enu_to_body":
        x, y, z = -x, -y, -z  # the conjugate: body-to-ENU
    c, s = (
        math.cos(0.5 * config.orientation_yaw_offset_rad),
        math.sin(0.5 * config.orientation_yaw_offset_rad),
    )
    # (c, 0, 0, s) ⊗ q: the heading offset, turning about ENU's up axis
    q: FloatArray = np.column_stack([c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w])
    return q
