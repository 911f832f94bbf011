"""Offline error-state EKF over one drive: the IMU predicts, GNSS position corrects.

Frames. Body: x forward, y left, z up (ROS REP-103). World: east-north-up (ENU) at the drive's
first GNSS fix (`karnet_data.stages.geo`). Gravity g = (0, 0, -9.80665) m/s² in ENU. The accelerometer
measures specific force including the gravity reaction: a level car at rest reads f = (0, 0, +9.81).

State. Nominal x = [p (3), v (3), q (4)], q = (w, x, y, z) the Hamilton quaternion that turns body
vectors into ENU, R = R(q); error state δx = [δp, δv, δθ] (9), the attitude error local to the body
(q_true = q ⊗ Exp(δθ)). IMU biases are neglected, as in the paper.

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
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from filterpy.kalman import update as kalman_update

from karnet_data.errors import ConfigError, SourceError
from karnet_data.records import (
    GNSS_COLUMNS,
    IMU_COLUMNS,
    IMU_ORIENTATION_COLUMNS,
    FloatArray,
    Int64Array,
    Stream,
)
from karnet_data.stages import geo

logger = logging.getLogger(__name__)

GRAVITY_Z_MPS2 = -9.80665  # g = (0, 0, GRAVITY_Z_MPS2) in ENU
NOMINAL_DIM = 10  # p, v, q(w, x, y, z)
ERROR_DIM = 9  # δp, δv, δθ
H_POSITION = np.hstack([np.eye(3), np.zeros((3, 6))])  # (3, 9): a fix observes δp
NS_PER_S = 1_000_000_000
OUTPUT_INDEX = [0, 1, 3, 4]  # [east_m, north_m, v_east_mps, v_north_mps] of the nominal state

_IMU, _GNSS, _SPEED, _FRAME = 0, 1, 2, 3  # event kinds, in their order at equal stamps
MIN_SPEED_UPDATE_MPS = 0.5  # below this the direction of v is undefined: no speed update


@dataclass(frozen=True, kw_only=True)
class EkfConfig:
    """Noise and initialisation; defaults for a car with a consumer IMU and 1 Hz GNSS.

    The IMU noise is per sample (white, held over the sample's dt), so it scales with the IMU rate:
    the defaults suit about 100 Hz, and are inflated above the sensors' datasheet noise for the
    car's vibration and the biases the filter neglects.
    """

    accel_noise_mps2: float = 0.5  # specific-force white noise std per IMU sample
    gyro_noise_radps: float = 0.01  # angular-rate white noise std per IMU sample
    gnss_sigma_m: float = 1.0  # horizontal fix std, each of east and north
    gnss_vertical_sigma_m: float = 2.0  # vertical fix std
    # "gyro": integrate the angular rate. "imu_orientation": take the IMU message's orientation at
    # every sample and ignore the gyro (for IMUs without a usable gyro, e.g. the Udacity CH03 sample).
    attitude: Literal["gyro", "imu_orientation"] = "gyro"
    gnss_gap_s: float = 2.0  # a gap between fixes longer than this is reported
    # The car's own speed report (wheel odometry), fused as |v_horizontal| when a speed stream is
    # given; None ignores it. Without it, 1 Hz fixes leave the heading, and so the velocity between
    # fixes, weakly observed: on highway-env the 2-D position error stayed at the fixes' own 1.4 m.
    speed_sigma_mps: float | None = 0.1
    # imu_orientation: what the message quaternion rotates into what (Udacity CH03: enu_to_body),
    # a heading offset applied after that, and the std of its error per axis (taken as white).
    orientation_frame: Literal["body_to_enu", "enu_to_body"] = "body_to_enu"
    orientation_yaw_offset_rad: float = 0.0
    orientation_sigma_rad: float = 0.02
    # initialisation (see `initialise`)
    init_baseline_s: float = 0.5  # the initial velocity is a chord over at least this long
    init_min_speed_mps: float = 2.0  # gyro mode: the heading is the chord's direction
    init_velocity_sigma_mps: float = 0.5  # added to the chord's std: speed change along it
    init_roll_pitch_sigma_rad: float = 0.05  # gyro mode: the start is level (road grade, bank)
    init_yaw_sigma_rad: float = 0.1  # gyro mode: heading = chord direction (no sideslip)

    def __post_init__(self) -> None:
        for name in ("gnss_sigma_m", "gnss_vertical_sigma_m", "gnss_gap_s", "init_baseline_s"):
            _check_number(name, getattr(self, name), positive=True)
        for name in (
            "accel_noise_mps2",
            "gyro_noise_radps",
            "orientation_sigma_rad",
            "init_min_speed_mps",
            "init_velocity_sigma_mps",
            "init_roll_pitch_sigma_rad",
            "init_yaw_sigma_rad",
        ):
            _check_number(name, getattr(self, name), positive=False)
        _check_number("orientation_yaw_offset_rad", self.orientation_yaw_offset_rad, positive=None)
        if self.speed_sigma_mps is not None:
            _check_number("speed_sigma_mps", self.speed_sigma_mps, positive=True)
        _check_choice("attitude", self.attitude, ("gyro", "imu_orientation"))
        _check_choice("orientation_frame", self.orientation_frame, ("body_to_enu", "enu_to_body"))


def _check_number(name: str, value: object, *, positive: bool | None) -> None:
    """Finite; and > 0 (positive=True), >= 0 (False) or anything (None)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"EkfConfig.{name} must be a finite number, got {value!r}")
    if positive is not None and (value < 0.0 or (positive and value == 0.0)):
        raise ConfigError(f"EkfConfig.{name} must be {'> 0' if positive else '>= 0'}, got {value!r}")


def _check_choice(name: str, value: object, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"EkfConfig.{name} must be one of {list(choices)}, got {value!r}")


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


# ------------------------------------------------------------------------------------------------
# Rotations. The kernels work on Python floats: for 3- and 4-vectors that is several times faster
# than numpy calls, and the IMU loop runs them for every sample.

Quat = tuple[float, float, float, float]  # (w, x, y, z)
Rot = tuple[float, float, float, float, float, float, float, float, float]  # row-major 3x3


def _rot(w: float, x: float, y: float, z: float) -> Rot:
    return (
        1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
        2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
        2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y),
    )  # fmt: skip


def _exp(rx: float, ry: float, rz: float) -> Quat:
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-12:
        return (1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz)
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), s * rx, s * ry, s * rz)


def _mul(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    w = aw * bw - ax * bx - ay * by - az * bz
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / n, x / n, y / n, z / n)


def quat_to_rot(q: FloatArray) -> FloatArray:
    """(3, 3) rotation matrix of the unit quaternion q = (w, x, y, z)."""
    w, x, y, z = q.tolist()
    return np.array(_rot(w, x, y, z)).reshape(3, 3)


def quat_exp(rotvec: FloatArray) -> FloatArray:
    """Exp(r): the unit quaternion of a rotation by |r| rad about r."""
    rx, ry, rz = rotvec.tolist()
    return np.array(_exp(rx, ry, rz))


def quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    """The Hamilton product a ⊗ b, renormalised."""
    aw, ax, ay, az = a.tolist()
    bw, bx, by, bz = b.tolist()
    return np.array(_mul((aw, ax, ay, az), (bw, bx, by, bz)))


def quat_from_yaw(yaw_rad: float) -> FloatArray:
    """A level attitude heading yaw_rad counter-clockwise from east."""
    return np.array(_exp(0.0, 0.0, yaw_rad))


def skew(v: FloatArray) -> FloatArray:
    """[v]×, so that [v]× u = v × u."""
    x, y, z = v.tolist()
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


# ------------------------------------------------------------------------------------------------
# The filter: pure propagate / predict / update

_F_IDENTITY = np.eye(ERROR_DIM)
_F_DT_INDEX = np.array([3, 13, 23])  # flat indices of F[0, 3], F[1, 4], F[2, 5]
# flat indices of the non-zeros of L Q Lᵀ: pp, pv, vp, vv and θθ diagonals
_Q_INDEX = np.array([0, 10, 20, 3, 13, 23, 27, 37, 47, 30, 40, 50, 60, 70, 80])


def _kinematics(
    x: FloatArray, f_body: FloatArray, w_body: FloatArray, dt_s: float
) -> tuple[list[float], Rot, tuple[float, float, float], Quat | None]:
    """`propagate` on floats: new nominal state, R(q), R(q) f and Exp(ω dt) (None when ω = 0)."""
    px, py, pz, vx, vy, vz, qw, qx, qy, qz = x.tolist()
    fx, fy, fz = f_body.tolist()
    r = _rot(qw, qx, qy, qz)
    ax = r[0] * fx + r[1] * fy + r[2] * fz  # R f: the specific force in ENU
    ay = r[3] * fx + r[4] * fy + r[5] * fz
    az = r[6] * fx + r[7] * fy + r[8] * fz
    az_g = az + GRAVITY_Z_MPS2
    h = 0.5 * dt_s * dt_s
    wx, wy, wz = w_body.tolist()
    q: Quat = (qw, qx, qy, qz)
    dq = _exp(wx * dt_s, wy * dt_s, wz * dt_s) if (wx or wy or wz) else None
    if dq is not None:
        q = _mul(q, dq)
    new = [
        px + dt_s * vx + h * ax, py + dt_s * vy + h * ay, pz + dt_s * vz + h * az_g,
        vx + dt_s * ax, vy + dt_s * ay, vz + dt_s * az_g, *q,
    ]  # fmt: skip
    return new, r, (ax, ay, az), dq


def propagate(x: FloatArray, f_body: FloatArray, w_body: FloatArray, dt_s: float) -> FloatArray:
    """The nominal motion model over dt_s, holding one IMU sample (f, ω):

    a  = R(q) f + g
    p' = p + v dt + ½ a dt²
    v' = v + a dt
    q' = q ⊗ Exp(ω dt)
    """
    return np.array(_kinematics(x, f_body, w_body, dt_s)[0])


def predict(
    x: FloatArray,
    P: FloatArray,
    f_body: FloatArray,
    w_body: FloatArray,
    dt_s: float,
    accel_noise_mps2: float,
    gyro_noise_radps: float,
) -> tuple[FloatArray, FloatArray]:
    """Propagate the nominal state (`propagate`) and the error covariance over dt_s.

    The error-state transition F (the Jacobian of `propagate`) and the noise Jacobian L, for white
    specific-force and angular-rate noise of std σa, σω per sample, Q = diag(σa² I, σω² I):

        F = [[I, I dt, -½ R[f]× dt²],      L = [[½ R dt², 0    ],
             [0, I,    -R[f]× dt   ],           [R dt,    0    ],
             [0, 0,    Exp(ω dt)ᵀ  ]]           [0,      -I dt ]]

        P' = F P Fᵀ + L Q Lᵀ,   L Q Lᵀ = [[¼dt⁴ σa² I, ½dt³ σa² I, 0        ],
                                          [½dt³ σa² I, dt² σa² I,  0        ],
                                          [0,          0,          dt² σω² I]]   (R Rᵀ = I)
    """
    new, r, (ax, ay, az), dq = _kinematics(x, f_body, w_body, dt_s)
    h = 0.5 * dt_s * dt_s
    R_fx = np.array([[0.0, -az, ay], [az, 0.0, -ax], [-ay, ax, 0.0]]) @ np.array(r).reshape(3, 3)
    F = _F_IDENTITY.copy()  # R_fx above is R [f]× = [R f]× R
    F.ravel()[_F_DT_INDEX] = dt_s
    F[0:3, 6:9] = R_fx * -h
    F[3:6, 6:9] = R_fx * -dt_s
    if dq is not None:
        F[6:9, 6:9] = np.array(_rot(*dq)).reshape(3, 3).T
    P_new = F @ P @ F.T
    va = accel_noise_mps2 * accel_noise_mps2
    pp, pv, vv = h * h * va, h * dt_s * va, dt_s * dt_s * va
    tt = (dt_s * gyro_noise_radps) ** 2
    P_new.ravel()[_Q_INDEX] += np.array([pp, pp, pp, pv, pv, pv, pv, pv, pv, vv, vv, vv, tt, tt, tt])
    return np.array(new), P_new


def update(x: FloatArray, P: FloatArray, z_enu_m: FloatArray, V: FloatArray) -> tuple[FloatArray, FloatArray]:
    """GNSS position update of the error state (prior δx = 0), injection and reset.

        y = z - p,  H = [I 0 0],  S = H P Hᵀ + V,  K = P Hᵀ S⁻¹,  δx = K y
        P = (I - K H) P (I - K H)ᵀ + K V Kᵀ            (Joseph form: stays symmetric PD)
        p += δp,  v += δv,  q = q ⊗ Exp(δθ)             (injection)
        P = G P Gᵀ,  G = blockdiag(I, I, I - [½ δθ]×)    (reset of δx to 0), then symmetrised

    The linear step is filterpy's `kalman.update`, which uses the Joseph form.
    """
    dx, P_post = kalman_update(np.zeros(ERROR_DIM), P, z_enu_m - x[0:3], V, H_POSITION)
    return _inject(x, dx, P_post)


def update_speed(
    x: FloatArray, P: FloatArray, speed_mps: float, sigma_mps: float
) -> tuple[FloatArray, FloatArray]:
    """Speed report update: the measured speed observes the horizontal speed s = |v_h|.

    y = speed - s,  H = [0, v_hᵀ / s, 0]  (1 x 9),  S = H P Hᵀ + σ²,  K = P Hᵀ S⁻¹
    then injection and reset as in `update`. Skipped (returned unchanged) below
    MIN_SPEED_UPDATE_MPS, where the direction of v is undefined.
    """
    s = math.hypot(x[3], x[4])
    if s < MIN_SPEED_UPDATE_MPS or speed_mps < MIN_SPEED_UPDATE_MPS:
        return x, P
    H = np.zeros((1, ERROR_DIM))
    H[0, 3], H[0, 4] = x[3] / s, x[4] / s
    dx, P_post = kalman_update(
        np.zeros(ERROR_DIM), P, np.array([speed_mps - s]), np.array([[sigma_mps**2]]), H
    )
    return _inject(x, dx, P_post)


def _inject(x: FloatArray, dx: FloatArray, P_post: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Add the error estimate to the nominal state and reset the error covariance."""
    x_new = np.empty(NOMINAL_DIM)
    x_new[0:6] = x[0:6] + dx[0:6]
    x_new[6:10] = quat_mul(x[6:10], quat_exp(dx[6:9]))
    G = np.eye(ERROR_DIM)
    G[6:9, 6:9] -= skew(0.5 * dx[6:9])
    P_new = G @ P_post @ G.T
    return x_new, 0.5 * (P_new + P_new.T)


def replace_attitude(
    x: FloatArray, P: FloatArray, q: FloatArray, sigma_rad: float
) -> tuple[FloatArray, FloatArray]:
    """Take a measured attitude as the nominal one: q' = q; δθ ~ N(0, σ² I), independent of δp, δv."""
    x_new = x.copy()
    x_new[6:10] = q
    P_new = P.copy()
    P_new[6:9, :] = 0.0
    P_new[:, 6:9] = 0.0
    P_new[6, 6] = P_new[7, 7] = P_new[8, 8] = sigma_rad * sigma_rad
    return x_new, P_new


# ------------------------------------------------------------------------------------------------
# Inputs


def _check_inputs(imu: Stream, gnss: Stream, frame_t_ns: Int64Array, config: EkfConfig) -> None:
    if len(gnss) == 0:
        raise SourceError(
            f"{gnss.name} stream has no fix: the EKF needs at least 2 GNSS fixes for its origin, "
            "position and velocity; check the drive's GNSS topic, or leave this drive out"
        )
    if len(gnss) < 2:
        raise SourceError(
            f"{gnss.name} stream has only 1 fix: the EKF needs at least 2 to estimate the initial "
            "velocity; leave this drive out or check the GNSS topic"
        )
    if len(imu) == 0:
        raise SourceError(
            f"{imu.name} stream is empty: the EKF predicts with IMU samples; check the IMU topic"
        )
    if gnss.columns[:3] != GNSS_COLUMNS:
        raise SourceError(f"{gnss.name} columns {gnss.columns} must start with {GNSS_COLUMNS}")
    if imu.columns[:6] != IMU_COLUMNS:
        raise SourceError(f"{imu.name} columns {imu.columns} must start with {IMU_COLUMNS}")
    needs_q = config.attitude == "imu_orientation"
    if needs_q and imu.columns[6:10] != IMU_ORIENTATION_COLUMNS:
        raise SourceError(
            f"attitude='imu_orientation' needs the IMU columns {IMU_ORIENTATION_COLUMNS} after "
            f"{IMU_COLUMNS}, but {imu.name} has {imu.columns}: read the message orientation, or "
            "use attitude='gyro'"
        )
    imu_columns = imu.columns[:10] if needs_q else IMU_COLUMNS
    fix = "drop or interpolate those samples in the source before the EKF"
    _check_finite_values(imu, imu.values[:, : len(imu_columns)], imu_columns, fix)
    _check_finite_values(gnss, gnss.values[:, :3], GNSS_COLUMNS, "drop those fixes in the source")
    for name, t_ns in ((imu.name, imu.t_ns), (gnss.name, gnss.t_ns), ("frame", frame_t_ns)):
        _check_stamps(name, t_ns)
    if config.attitude == "gyro" and not imu.values[:, 3:6].any():
        logger.warning(
            "%s angular rate is exactly 0 on all %d samples: the gyro is probably missing and the "
            "heading will never change; use attitude='imu_orientation' if the IMU has an orientation",
            imu.name,
            len(imu),
        )


def _check_finite_values(stream: Stream, values: FloatArray, columns: tuple[str, ...], fix: str) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        row, col = (int(i) for i in np.argwhere(bad)[0])
        raise SourceError(
            f"{stream.name} stream has NaN or inf in {int(bad.any(axis=1).sum())} sample(s), first "
            f"at sample {row} (t_ns={int(stream.t_ns[row])}) in column {columns[col]!r}: {fix}"
        )


def _check_stamps(name: str, t_ns: Int64Array) -> None:
    if t_ns.dtype != np.int64:
        raise SourceError(f"{name} stamps must be int64 nanoseconds, got dtype {t_ns.dtype}")
    if len(t_ns) > 1 and not bool(np.all(np.diff(t_ns) > 0)):
        raise SourceError(
            f"{name} stamps are not strictly increasing: sort and de-duplicate them before the EKF"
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


# ------------------------------------------------------------------------------------------------
# Initialisation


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
    baseline_ns = round(config.init_baseline_s * NS_PER_S)
    chord_start = np.searchsorted(gnss_t_ns, gnss_t_ns - baseline_ns, side="right") - 1
    for j in range(1, len(gnss_t_ns)):
        i = int(chord_start[j])
        if i < 0 or int(gnss_t_ns[j]) < int(imu.t_ns[0]):
            continue
        T_s = (int(gnss_t_ns[j]) - int(gnss_t_ns[i])) / NS_PER_S
        v = (fixes[j] - fixes[i]) / T_s
        if config.attitude == "gyro" and math.hypot(v[0], v[1]) < config.init_min_speed_mps:
            continue
        held = int(np.searchsorted(imu.t_ns, gnss_t_ns[j], side="right")) - 1
        q, att_var = _initial_attitude(imu_q, held, v, config)
        P = np.zeros((ERROR_DIM, ERROR_DIM))
        V = gnss_covariance(config)
        P[0:3, 0:3] = V
        P[0:3, 3:6] = P[3:6, 0:3] = V / T_s
        P[3:6, 3:6] = 2.0 * V / T_s**2 + config.init_velocity_sigma_mps**2 * np.eye(3)
        P[6:9, 6:9] = np.diag(att_var)
        return Initial(fix_index=j, chord_start_index=i, x=np.concatenate([fixes[j], v, q]), P=P)
    raise SourceError(_no_start_message(imu, gnss_t_ns, config))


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


# ------------------------------------------------------------------------------------------------
# The drive


def run_ekf(
    imu: Stream, gnss: Stream, frame_t_ns: Int64Array, config: EkfConfig, speed: Stream | None = None
) -> EkfResult:
    """Filter one drive offline and sample its state at the camera frames (module docstring).

    `speed` (column speed_mps), when given and `config.speed_sigma_mps` is set, is fused too.
    """
    frame_t_ns = np.asarray(frame_t_ns)
    _check_inputs(imu, gnss, frame_t_ns, config)
    origin = (float(gnss.values[0, 0]), float(gnss.values[0, 1]), float(gnss.values[0, 2]))
    fixes = geo.geodetic_to_enu(gnss.values[:, 0], gnss.values[:, 1], gnss.values[:, 2], origin)
    imu_q = imu_quaternions(imu, config) if config.attitude == "imu_orientation" else None
    init = initialise(imu, imu_q, gnss.t_ns, fixes, config)
    corrected = np.full((len(frame_t_ns), 4), np.nan)
    predicted = np.full((len(frame_t_ns), 4), np.nan)
    if speed is None or config.speed_sigma_mps is None:
        speed = Stream("speed", np.zeros(0, np.int64), np.zeros((0, 1)), ("speed_mps",))
    residuals = _filter(imu, imu_q, gnss.t_ns, fixes, speed, frame_t_ns, init, config, corrected, predicted)
    gaps, longest_s = _gap_summary(gnss.t_ns, config.gnss_gap_s)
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
    init: Initial,
    config: EkfConfig,
    corrected: FloatArray,
    predicted: FloatArray,
) -> list[float]:
    """The event loop: fills `corrected` and `predicted` in place; returns the update residuals."""
    start_ns = int(gnss_t_ns[init.fix_index])
    x, P = init.x, init.P
    V = gnss_covariance(config)
    sa, sw, so = config.accel_noise_mps2, config.gyro_noise_radps, config.orientation_sigma_rad
    f_all = imu.values[:, 0:3]
    w_all = np.zeros_like(f_all) if imu_q is not None else imu.values[:, 3:6]  # gyro unused
    held = int(np.searchsorted(imu.t_ns, start_ns, side="right")) - 1
    f, w = f_all[held], w_all[held]
    next_dt_s = _frame_intervals_s(frame_t_ns)
    residuals: list[float] = []
    t_state = start_ns
    speeds = speed.values[:, 0]
    for t, kind, k in zip(*_events(imu.t_ns, gnss_t_ns, speed.t_ns, frame_t_ns, start_ns), strict=True):
        if kind == _FRAME:
            x_frame = propagate(x, f, w, (t - t_state) / NS_PER_S) if t > t_state else x
            corrected[k] = x_frame[OUTPUT_INDEX]
            predicted[k] = propagate(x_frame, f, w, next_dt_s[k])[OUTPUT_INDEX]
            continue
        if t > t_state:
            x, P = predict(x, P, f, w, (t - t_state) / NS_PER_S, sa, sw)
            t_state = t
        if kind == _IMU:
            f, w = f_all[k], w_all[k]
            if imu_q is not None:
                x, P = replace_attitude(x, P, imu_q[k], so)
        elif kind == _SPEED:
            x, P = update_speed(x, P, float(speeds[k]), float(config.speed_sigma_mps or 0.0))
        else:
            x, P = update(x, P, fixes[k], V)
            residuals.append(math.hypot(fixes[k, 0] - x[0], fixes[k, 1] - x[1]))
    return residuals


def _events(
    imu_t_ns: Int64Array, gnss_t_ns: Int64Array, speed_t_ns: Int64Array, frame_t_ns: Int64Array, start_ns: int
) -> tuple[list[int], list[int], list[int]]:
    """Stamps, kinds and indices of the IMU, GNSS and speed events after the start and the frames
    at or after it, sorted by (stamp, kind)."""
    streams = [(imu_t_ns, _IMU), (gnss_t_ns, _GNSS), (speed_t_ns, _SPEED)]
    indices = [np.flatnonzero(t_ns > start_ns) for t_ns, _ in streams]
    frame_idx = np.flatnonzero(frame_t_ns >= start_ns)
    t = np.concatenate(
        [t_ns[i] for (t_ns, _), i in zip(streams, indices, strict=True)] + [frame_t_ns[frame_idx]]
    )
    kind = np.repeat([k for _, k in streams] + [_FRAME], [len(i) for i in indices] + [len(frame_idx)])
    index = np.concatenate([*indices, frame_idx])
    order = np.lexsort((kind, t))
    return t[order].tolist(), kind[order].tolist(), index[order].tolist()


def _frame_intervals_s(frame_t_ns: Int64Array) -> list[float]:
    """Interval to the next frame in s; the last frame gets the median (0.0 for a single frame)."""
    if len(frame_t_ns) < 2:
        return [0.0] * len(frame_t_ns)
    dt_ns = np.diff(frame_t_ns)
    intervals: list[float] = (np.append(dt_ns, np.median(dt_ns)) / NS_PER_S).tolist()
    return intervals


def _gap_summary(gnss_t_ns: Int64Array, gap_s: float) -> tuple[int, float]:
    dt_ns = np.diff(gnss_t_ns)
    return int((dt_ns > round(gap_s * NS_PER_S)).sum()), float(dt_ns.max()) / NS_PER_S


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
