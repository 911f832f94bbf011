"""ekf: the error-state EKF against the exact Kalman filter, a synthetic drive, and every failure."""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st

from karnet_data import config as config_io
from karnet_data.errors import ConfigError, SourceError
from karnet_data.records import (
    GNSS_COLUMNS,
    IMU_COLUMNS,
    IMU_ORIENTATION_COLUMNS,
    FloatArray,
    Int64Array,
    Stream,
)
from karnet_data.stages.ekf import (
    ERROR_DIM,
    EkfConfig,
    EkfResult,
    predict,
    propagate,
    quat_exp,
    quat_from_yaw,
    quat_mul,
    quat_to_rot,
    replace_attitude,
    update,
)
from karnet_data.stages.geo import enu_to_geodetic, geodetic_to_enu
from karnet_data.stages.observe import run_ekf

T0_NS = 1_479_424_215_885_702_800  # a 2016 epoch stamp: float seconds would lose ~0.2 µs here
SIM_ORIGIN = (37.545265, -122.326492, 8.13)
G_MPS2 = 9.80665


def stamps(t_s: FloatArray) -> Int64Array:
    return T0_NS + np.round(np.asarray(t_s) * 1e9).astype(np.int64)


def seconds(t_ns: Int64Array) -> FloatArray:
    return (np.asarray(t_ns) - T0_NS) / 1e9


def imu_stream(t_s: FloatArray, f: FloatArray, w: FloatArray, q_xyzw: FloatArray | None = None) -> Stream:
    if q_xyzw is None:
        return Stream("imu", stamps(t_s), np.hstack([f, w]), IMU_COLUMNS)
    values = np.hstack([f, w, q_xyzw])
    return Stream("imu", stamps(t_s), values, IMU_COLUMNS + IMU_ORIENTATION_COLUMNS)


def gnss_stream(t_s: FloatArray, enu: FloatArray) -> Stream:
    return Stream("gnss", stamps(t_s), enu_to_geodetic(enu, SIM_ORIGIN), GNSS_COLUMNS)


def in_result_frame(enu_sim: FloatArray, result: EkfResult) -> FloatArray:
    """Simulator ENU (origin SIM_ORIGIN) in the result's ENU frame (origin: its first fix)."""
    lla = enu_to_geodetic(enu_sim, SIM_ORIGIN)
    return geodetic_to_enu(lla[:, 0], lla[:, 1], lla[:, 2], result.origin_lla)


# ------------------------------------------------------------------------------------------------
# A synthetic, 3-D consistent drive


@dataclass(frozen=True)
class SyntheticDrive:
    imu: Stream  # 100 Hz, with the true orientation as (qx, qy, qz, qw) after the IMU columns
    gnss: Stream  # 1 Hz, between IMU samples
    frame_t_ns: Int64Array  # 20 Hz, on neither clock
    truth_p: FloatArray  # (N, 3) ENU at the frames, simulator origin
    truth_v: FloatArray  # (N, 3)


def _kinematics(t: FloatArray) -> tuple[FloatArray, ...]:
    """Speed with accelerating and braking (±1.3 m/s²), a winding heading (lateral up to 1.5 m/s²),
    a rolling hill (grade ±3 %); the car points along its velocity."""
    s = 15.0 + 6.0 * np.sin(2 * np.pi * t / 30)
    ds = 6.0 * 2 * np.pi / 30 * np.cos(2 * np.pi * t / 30)
    psi = 0.7 + 0.01 * t + 0.6 * np.sin(2 * np.pi * t / 50)
    dpsi = 0.01 + 0.6 * 2 * np.pi / 50 * np.cos(2 * np.pi * t / 50)
    gam = 0.03 * np.sin(2 * np.pi * t / 60)
    dgam = 0.03 * 2 * np.pi / 60 * np.cos(2 * np.pi * t / 60)
    return s, ds, psi, dpsi, gam, dgam


def _velocity_acceleration(t: FloatArray) -> tuple[FloatArray, FloatArray]:
    s, ds, psi, dpsi, gam, dgam = _kinematics(t)
    d = np.column_stack([np.cos(psi) * np.cos(gam), np.sin(psi) * np.cos(gam), np.sin(gam)])
    dd = np.column_stack(
        [
            -np.sin(psi) * np.cos(gam) * dpsi - np.cos(psi) * np.sin(gam) * dgam,
            np.cos(psi) * np.cos(gam) * dpsi - np.sin(psi) * np.sin(gam) * dgam,
            np.cos(gam) * dgam,
        ]
    )
    return s[:, None] * d, ds[:, None] * d + s[:, None] * dd


def synthetic_drive(
    duration_s: float = 120.0,
    seed: int = 0,
    accel_noise_mps2: float = 0.1,
    gyro_noise_radps: float = 0.005,
    gnss_sigma_m: float = 1.0,
    gnss_vertical_sigma_m: float = 2.0,
    imu_hz: float = 100.0,
) -> SyntheticDrive:
    """Body attitude R = Rz(ψ) Ry(-γ); f = Rᵀ (a - g), ω from the Euler rates; positions integrated
    from the analytic velocity on a 1 kHz grid. Noise: white, per sample."""
    rng = np.random.default_rng(seed)
    fine_t = np.arange(0.0, duration_s + 1.0, 0.001)
    fine_v, _ = _velocity_acceleration(fine_t)
    steps = 0.5 * (fine_v[1:] + fine_v[:-1]) * 0.001
    fine_p = np.vstack([np.zeros(3), np.cumsum(steps, axis=0)])

    def position(t: FloatArray) -> FloatArray:
        return np.column_stack([np.interp(t, fine_t, fine_p[:, i]) for i in range(3)])

    t = np.arange(int(duration_s * imu_hz)) / imu_hz
    _, a = _velocity_acceleration(t)
    _, _, psi, dpsi, gam, dgam = _kinematics(t)
    theta, dtheta = -gam, -dgam
    cz, sz, cy, sy = np.cos(psi), np.sin(psi), np.cos(theta), np.sin(theta)
    R = np.zeros((len(t), 3, 3))  # Rz(psi) @ Ry(theta)
    R[:, 0] = np.column_stack([cz * cy, -sz, cz * sy])
    R[:, 1] = np.column_stack([sz * cy, cz, sz * sy])
    R[:, 2] = np.column_stack([-sy, np.zeros_like(t), cy])
    f = np.einsum("nji,nj->ni", R, a - np.array([0.0, 0.0, -G_MPS2]))  # Rᵀ (a - g)
    w = np.column_stack([-sy * dpsi, dtheta, cy * dpsi])
    f += rng.normal(0.0, accel_noise_mps2, f.shape)
    w += rng.normal(0.0, gyro_noise_radps, w.shape)
    hz, hy = 0.5 * psi, 0.5 * theta  # q = qz(psi) ⊗ qy(theta), stored (x, y, z, w)
    q = np.column_stack(
        [
            -np.sin(hz) * np.sin(hy),
            np.cos(hz) * np.sin(hy),
            np.sin(hz) * np.cos(hy),
            np.cos(hz) * np.cos(hy),
        ]
    )
    fix_t = np.arange(0.503, duration_s, 1.0)
    sigma = np.array([gnss_sigma_m, gnss_sigma_m, gnss_vertical_sigma_m])
    fixes = position(fix_t) + rng.normal(0.0, 1.0, (len(fix_t), 3)) * sigma
    frame_t = np.arange(0.0123, duration_s, 0.05)
    return SyntheticDrive(
        imu=imu_stream(t, f, w, q),
        gnss=gnss_stream(fix_t, fixes),
        frame_t_ns=stamps(frame_t),
        truth_p=position(frame_t),
        truth_v=_velocity_acceleration(frame_t)[0],
    )


@dataclass(frozen=True)
class Errors:
    position_rmse_m: float  # horizontal (2-D) RMSE of `corrected` over the initialised frames
    position_axis_rmse_m: float  # the same per axis: comparable with a per-axis GNSS sigma
    settled_position_rmse_m: float  # 2-D, frames 20 s after the first fix
    velocity_rmse_mps: float  # horizontal velocity vector
    speed_rmse_mps: float  # horizontal speed
    raw_fix_rmse_m: float  # 2-D RMSE of the fixes themselves


def errors(drive: SyntheticDrive, result: EkfResult) -> Errors:
    ok = ~np.isnan(result.corrected[:, 0])
    p_true = in_result_frame(drive.truth_p, result)[ok, :2]
    v_true = drive.truth_v[ok, :2]
    dp = result.corrected[ok, :2] - p_true
    dv = result.corrected[ok, 2:] - v_true
    speed = np.hypot(*result.corrected[ok, 2:].T) - np.hypot(*v_true.T)
    settled = seconds(drive.frame_t_ns[ok]) > seconds(drive.gnss.t_ns[0]) + 20.0
    g = drive.gnss.values
    fixes = geodetic_to_enu(g[:, 0], g[:, 1], g[:, 2], SIM_ORIGIN)
    fix_s, frame_s = seconds(drive.gnss.t_ns), seconds(drive.frame_t_ns)
    at_fix = [np.interp(fix_s, frame_s, drive.truth_p[:, i]) for i in (0, 1)]  # 20 Hz: mm-exact
    raw = np.hypot(fixes[:, 0] - at_fix[0], fixes[:, 1] - at_fix[1])

    def rms(x: FloatArray) -> float:
        return float(np.sqrt(np.mean(np.square(x))))

    return Errors(
        position_rmse_m=rms(np.hypot(*dp.T)),
        position_axis_rmse_m=rms(dp),
        settled_position_rmse_m=rms(np.hypot(*dp[settled].T)),
        velocity_rmse_mps=rms(np.hypot(*dv.T)),
        speed_rmse_mps=rms(speed),
        raw_fix_rmse_m=rms(raw),
    )


@pytest.fixture(scope="module")
def drive() -> SyntheticDrive:
    return synthetic_drive()


@pytest.fixture(scope="module")
def drive_result(drive: SyntheticDrive) -> EkfResult:
    return run_ekf(drive.imu, drive.gnss, drive.frame_t_ns, EkfConfig())


# ------------------------------------------------------------------------------------------------
# Oracle: on a linear model the EKF is the exact Kalman filter


def linear_matrices(dt: float, sigma_a: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """F, B, Q of the 6-D [p, v] model driven by the ENU acceleration u, per-sample noise sigma_a."""
    eye = np.eye(3)
    F = np.block([[eye, dt * eye], [np.zeros((3, 3)), eye]])
    B = np.vstack([0.5 * dt * dt * eye, dt * eye])
    Q = sigma_a**2 * B @ B.T
    return F, B, Q


def test_predict_and_update_equal_filterpy_kalman_filter_on_a_linear_model() -> None:
    rng = np.random.default_rng(7)
    sigma_a, V = 0.3, np.diag([1.0, 1.0, 4.0])
    R = quat_to_rot(quat_from_yaw(0.8))  # fixed attitude: zero gyro, zero attitude covariance
    x = np.concatenate([[10.0, -20.0, 1.0], [12.0, 9.0, 0.1], quat_from_yaw(0.8)])
    A = rng.normal(size=(6, 6))
    P = np.zeros((ERROR_DIM, ERROR_DIM))
    P[:6, :6] = A @ A.T + np.eye(6)
    kf = KalmanFilter(dim_x=6, dim_z=3, dim_u=3)
    kf.x, kf.P, kf.H, kf.R = x[:6].copy(), P[:6, :6].copy(), np.eye(3, 6), V
    for step in range(1500):
        f = np.array([0.0, 0.0, G_MPS2]) + rng.normal(0.0, 1.5, 3)
        dt = float(rng.uniform(0.008, 0.012))
        x, P = predict(x, P, f, np.zeros(3), dt, sigma_a, 0.0)
        F, B, Q = linear_matrices(dt, sigma_a)
        kf.predict(u=R @ f + np.array([0.0, 0.0, -G_MPS2]), B=B, F=F, Q=Q)
        if step % 100 == 99:
            z = x[:3] + rng.normal(0.0, 2.0, 3)
            x, P = update(x, P, z, V)
            kf.update(z)
        np.testing.assert_allclose(x[:6], kf.x, rtol=1e-11, atol=1e-9)
        np.testing.assert_allclose(P[:6, :6], kf.P, rtol=1e-9, atol=1e-9)
        assert not P[6:, :].any() and not P[:, 6:].any()  # δθ stays exactly 0


def test_run_ekf_equals_filterpy_kalman_filter_on_a_linear_drive() -> None:
    """The whole drive: initialisation, event order, fixes between IMU samples, frame sampling."""
    rng = np.random.default_rng(3)
    imu_t = np.arange(0.0, 12.0, 0.01) + rng.uniform(0.0, 0.002, 1200)  # jittered 100 Hz
    f_body = np.tile([0.0, 0.0, G_MPS2], (len(imu_t), 1))
    moving = imu_t > 2.0  # horizontal specific force after the start
    f_body[moving, :2] = rng.normal(0.0, 1.0, (int(moving.sum()), 2))
    fix_t = np.arange(0.25, 12.0, 1.0)
    enu = np.column_stack([15.0 * fix_t, 5.0 * fix_t, 0.1 * fix_t]) + rng.normal(0, 1, (12, 3))
    frame_t = np.arange(0.0, 12.0, 0.05) + 0.0031
    cfg = EkfConfig(gyro_noise_radps=0.0, init_roll_pitch_sigma_rad=0.0, init_yaw_sigma_rad=0.0)
    imu = imu_stream(imu_t, f_body, np.zeros_like(f_body))
    gnss = gnss_stream(fix_t, enu)
    result = run_ekf(imu, gnss, stamps(frame_t), cfg)

    g = gnss.values
    z = geodetic_to_enu(g[:, 0], g[:, 1], g[:, 2], result.origin_lla)
    T = fix_t[1] - fix_t[0]
    V = np.diag([cfg.gnss_sigma_m**2] * 2 + [cfg.gnss_vertical_sigma_m**2])
    kf = KalmanFilter(dim_x=6, dim_z=3, dim_u=3)
    kf.x = np.concatenate([z[1], (z[1] - z[0]) / T])
    kf.P = np.block([[V, V / T], [V / T, 2 * V / T**2 + cfg.init_velocity_sigma_mps**2 * np.eye(3)]])
    kf.H, kf.R = np.eye(3, 6), V
    R = quat_to_rot(quat_from_yaw(math.atan2(kf.x[4], kf.x[3])))
    gravity = np.array([0.0, 0.0, -G_MPS2])
    events = sorted(
        [(t, 0, i) for i, t in enumerate(stamps(imu_t)) if t > stamps(fix_t)[1]]
        + [(t, 1, i) for i, t in enumerate(stamps(fix_t)) if i > 1]
        + [(t, 2, i) for i, t in enumerate(stamps(frame_t)) if t >= stamps(fix_t)[1]]
    )
    held = int(np.searchsorted(imu.t_ns, gnss.t_ns[1], side="right")) - 1
    t_state = int(gnss.t_ns[1])
    expected = np.full((len(frame_t), 4), np.nan)
    for t, kind, i in events:
        u = R @ f_body[held] + gravity
        if kind == 2:
            F, B, _ = linear_matrices((t - t_state) / 1e9, 0.0)
            expected[i] = (F @ kf.x + B @ u)[[0, 1, 3, 4]]
            continue
        F, B, Q = linear_matrices((t - t_state) / 1e9, cfg.accel_noise_mps2)
        kf.predict(u=u, B=B, F=F, Q=Q)
        t_state = t
        if kind == 0:
            held = i
        else:
            kf.update(z[i])
    np.testing.assert_allclose(result.corrected, expected, rtol=1e-11, atol=1e-9)
    assert np.isnan(result.corrected[frame_t < fix_t[1]]).all()
    assert result.fixes_used == 12


def test_predict_covariance_uses_the_jacobian_of_propagate() -> None:
    """F from predict equals the finite-difference Jacobian of propagate in the error coordinates."""
    rng = np.random.default_rng(1)
    q = rng.normal(size=4)
    x = np.concatenate([rng.normal(size=3), 5.0 * rng.normal(size=3), q / np.linalg.norm(q)])
    f, w, dt = rng.normal(size=3) + np.array([0.0, 0.0, G_MPS2]), 0.5 * rng.normal(size=3), 0.05
    x_next = propagate(x, f, w, dt)

    def error(true: FloatArray) -> FloatArray:  # [δp, δv, δθ] with q_true = q ⊗ Exp(δθ)
        conj = x_next[6:] * np.array([1.0, -1.0, -1.0, -1.0])
        dq = quat_mul(conj, true[6:])
        return np.concatenate([true[:6] - x_next[:6], 2.0 * dq[1:] / dq[0]])

    eps = 1e-6
    F = np.zeros((ERROR_DIM, ERROR_DIM))
    for i in range(ERROR_DIM):
        d = np.zeros(ERROR_DIM)
        d[i] = eps
        perturbed = np.concatenate([x[:6] + d[:6], quat_mul(x[6:], quat_exp(d[6:]))])
        F[:, i] = error(propagate(perturbed, f, w, dt)) / eps
    A = rng.normal(size=(ERROR_DIM, ERROR_DIM))
    P0 = A @ A.T
    _, P1 = predict(x, P0, f, w, dt, 0.0, 0.0)
    np.testing.assert_allclose(P1, F @ P0 @ F.T, atol=1e-5 * np.abs(P1).max())


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(min_value=0, max_value=2**31 - 1), use_orientation=st.booleans())
def test_covariance_stays_symmetric_positive_definite(seed: int, use_orientation: bool) -> None:
    rng = np.random.default_rng(seed)
    x = np.concatenate([np.zeros(3), [20.0, 3.0, 0.0], quat_from_yaw(float(rng.uniform(-3, 3)))])
    P = np.diag([1.0, 1.0, 4.0, 2.0, 2.0, 8.0, 0.01, 0.01, 0.04])
    V = np.diag([1.0, 1.0, 4.0])
    for step in range(2500):
        f = np.array([0.0, 0.0, G_MPS2]) + rng.normal(0.0, 2.0, 3)
        w = rng.normal(0.0, 0.3, 3)
        x, P = predict(x, P, f, w, float(rng.uniform(0.005, 0.015)), 0.5, 0.01)
        if use_orientation:
            x, P = replace_attitude(x, P, x[6:], 0.02)
        if step % 50 == 49:
            x, P = update(x, P, x[:3] + rng.normal(0.0, 3.0, 3), V)
            np.testing.assert_array_equal(P, P.T)
            assert np.linalg.eigvalsh(P).min() > 0.0
    assert np.linalg.norm(P - P.T) <= 1e-12 * np.linalg.norm(P)
    assert np.linalg.eigvalsh(P).min() > 0.0


# ------------------------------------------------------------------------------------------------
# The synthetic drive: accuracy, outputs, causality


def test_synthetic_drive_is_filtered_below_the_gnss_noise(
    drive: SyntheticDrive, drive_result: EkfResult
) -> None:
    e = errors(drive, drive_result)
    # Pinned (seed 0, default config; IMU noise 0.1 m/s², 0.005 rad/s per sample, GNSS σ 1 m).
    assert e.position_rmse_m == pytest.approx(1.140, abs=0.03)
    assert e.position_axis_rmse_m == pytest.approx(0.806, abs=0.03)
    assert e.settled_position_rmse_m == pytest.approx(0.896, abs=0.03)
    assert e.velocity_rmse_mps == pytest.approx(0.593, abs=0.03)
    assert e.speed_rmse_mps == pytest.approx(0.353, abs=0.03)
    assert e.raw_fix_rmse_m == pytest.approx(1.509, abs=0.001)
    # The claims behind the pins.
    assert e.position_axis_rmse_m < 1.0  # below the per-axis GNSS sigma
    assert e.position_rmse_m < 0.8 * e.raw_fix_rmse_m  # 2-D: below the fixes' own 2-D error
    assert e.settled_position_rmse_m < 1.0
    assert e.speed_rmse_mps < 0.5
    assert drive_result.fix_residual_rms_m == pytest.approx(1.107, abs=0.03)


def test_drive_summary_counts_fixes_and_no_gaps(drive: SyntheticDrive, drive_result: EkfResult) -> None:
    assert drive_result.fixes_used == len(drive.gnss) == 120
    assert drive_result.gnss_gaps == 0
    assert drive_result.longest_gnss_gap_s == pytest.approx(1.0)
    assert drive_result.origin_lla == tuple(drive.gnss.values[0])


def test_frames_before_the_initialising_fix_are_nan(drive: SyntheticDrive, drive_result: EkfResult) -> None:
    before = drive.frame_t_ns < drive.gnss.t_ns[1]  # the chord 0.503 s -> 1.503 s
    assert before.sum() == 30
    assert np.isnan(drive_result.corrected[before]).all()
    assert np.isnan(drive_result.predicted[before]).all()
    assert np.isfinite(drive_result.corrected[~before]).all()
    assert np.isfinite(drive_result.predicted[~before]).all()


def test_a_frame_at_a_fix_stamp_sees_that_fix(drive: SyntheticDrive) -> None:
    frames = drive.gnss.t_ns[2:]  # every fix applied as an update
    result = run_ekf(drive.imu, drive.gnss, frames, EkfConfig())
    g = drive.gnss.values[2:]
    fixes = geodetic_to_enu(g[:, 0], g[:, 1], g[:, 2], result.origin_lla)
    distance = np.hypot(*(result.corrected[:, :2] - fixes[:, :2]).T)
    assert float(np.sqrt(np.mean(distance**2))) == pytest.approx(result.fix_residual_rms_m, rel=1e-9)
    before = run_ekf(drive.imu, drive.gnss, frames - 1, EkfConfig())  # 1 ns before each fix
    prior = np.hypot(*(before.corrected[:, :2] - fixes[:, :2]).T)
    assert float(np.sqrt(np.mean(prior**2))) > 1.1 * result.fix_residual_rms_m


def test_predicted_is_the_motion_model_to_the_next_frame_at_constant_velocity() -> None:
    t = np.arange(0.0, 20.0, 0.01)
    f = np.tile([0.0, 0.0, G_MPS2], (len(t), 1))  # level, unaccelerated: a = R f + g = 0
    fix_t = np.arange(0.5, 20.0, 1.0)
    velocity = np.array([18.0, -7.0, 0.0])
    frame_t = np.arange(0.0, 20.0, 0.05) + 0.013
    imu = imu_stream(t, f, np.zeros_like(f))
    result = run_ekf(imu, gnss_stream(fix_t, fix_t[:, None] * velocity), stamps(frame_t), EkfConfig())
    ok = ~np.isnan(result.corrected[:, 0])
    pairs = ok[:-1] & ok[1:]
    np.testing.assert_allclose(result.predicted[:-1][pairs], result.corrected[1:][pairs], atol=1e-6)
    truth = in_result_frame(frame_t[ok, None] * velocity, result)
    np.testing.assert_allclose(result.corrected[ok, :2], truth[:, :2], atol=1e-5)
    v_truth = in_result_frame((frame_t[ok, None] + 1.0) * velocity, result) - truth  # its ENU axes
    np.testing.assert_allclose(result.corrected[ok, 2:], v_truth[:, :2], atol=1e-5)
    # the last frame extrapolates by the median frame interval (50 ms)
    last = result.corrected[-1]
    np.testing.assert_allclose(result.predicted[-1], last + 0.05 * np.r_[last[2:], 0.0, 0.0], atol=1e-6)


def test_outputs_are_causal() -> None:
    drive = synthetic_drive(duration_s=30.0)
    k = 300  # frame at 15.01 s
    result = run_ekf(drive.imu, drive.gnss, drive.frame_t_ns, EkfConfig())
    cut = drive.frame_t_ns[k]
    imu_values = drive.imu.values.copy()
    imu_values[drive.imu.t_ns > cut, :6] += 3.0  # change every later IMU sample ...
    gnss_values = drive.gnss.values.copy()
    gnss_values[drive.gnss.t_ns > cut, :2] += 1e-4  # ... and every later fix (about 10 m)
    changed = run_ekf(
        dataclasses.replace(drive.imu, values=imu_values),
        dataclasses.replace(drive.gnss, values=gnss_values),
        drive.frame_t_ns,
        EkfConfig(),
    )
    np.testing.assert_array_equal(changed.corrected[: k + 1], result.corrected[: k + 1])
    np.testing.assert_array_equal(changed.predicted[: k + 1], result.predicted[: k + 1])
    assert not np.allclose(changed.corrected[k + 1 :], result.corrected[k + 1 :])


def test_frames_do_not_change_the_filter(drive: SyntheticDrive, drive_result: EkfResult) -> None:
    every_other = run_ekf(drive.imu, drive.gnss, drive.frame_t_ns[::2], EkfConfig())
    np.testing.assert_array_equal(every_other.corrected, drive_result.corrected[::2])


def test_gnss_gaps_are_counted_and_predicted_through(drive: SyntheticDrive) -> None:
    fix_s = seconds(drive.gnss.t_ns)
    keep = (fix_s < 40.0) | (fix_s > 52.0)  # a 13 s outage
    gnss = Stream("gnss", drive.gnss.t_ns[keep], drive.gnss.values[keep], GNSS_COLUMNS)
    result = run_ekf(drive.imu, gnss, drive.frame_t_ns, EkfConfig())
    assert result.gnss_gaps == 1
    assert result.longest_gnss_gap_s == pytest.approx(13.0)
    in_gap = (seconds(drive.frame_t_ns) > 40.0) & (seconds(drive.frame_t_ns) < 52.6)
    assert np.isfinite(result.corrected[in_gap]).all()
    truth = in_result_frame(drive.truth_p[in_gap], result)
    drift = np.hypot(*(result.corrected[in_gap, :2] - truth[:, :2]).T)
    assert drift.max() == pytest.approx(4.66, abs=0.3)  # after about 230 m without a fix
    assert drift.max() < 6.0  # the IMU carries the state through 13 s of curves and braking
    assert run_ekf(drive.imu, gnss, drive.frame_t_ns, EkfConfig(gnss_gap_s=20.0)).gnss_gaps == 0


def test_imu_orientation_mode_follows_the_given_attitude(drive: SyntheticDrive) -> None:
    imu, gnss = _subset(drive.imu, slice(0, 6000)), _subset(drive.gnss, slice(0, 60))  # 60 s
    frames = drive.frame_t_ns[:1200]
    result = run_ekf(imu, gnss, frames, EkfConfig(attitude="imu_orientation"))
    ok = ~np.isnan(result.corrected[:, 0])
    truth = in_result_frame(drive.truth_p[:1200], result)
    assert np.sqrt(np.mean(np.sum((result.corrected[ok, :2] - truth[ok, :2]) ** 2, axis=1))) < 1.3
    # the same attitude given as ENU-to-body (conjugate), or with its heading turned by -0.3 rad
    # and the offset in the config, gives the same filter
    conj = imu.values.copy()
    conj[:, 6:9] *= -1.0
    conj_result = run_ekf(
        dataclasses.replace(imu, values=conj),
        gnss,
        frames,
        EkfConfig(attitude="imu_orientation", orientation_frame="enu_to_body"),
    )
    np.testing.assert_allclose(conj_result.corrected, result.corrected, atol=1e-9)
    turned = imu.values.copy()
    xyzw = turned[:, 6:10]
    q = np.column_stack([xyzw[:, 3], xyzw[:, :3]])
    turned[:, 6:10] = np.array([np.roll(quat_mul(quat_from_yaw(-0.3), row), -1) for row in q])
    turned_result = run_ekf(
        dataclasses.replace(imu, values=turned),
        gnss,
        frames,
        EkfConfig(attitude="imu_orientation", orientation_yaw_offset_rad=0.3),
    )
    np.testing.assert_allclose(turned_result.corrected, result.corrected, atol=1e-9)


# ------------------------------------------------------------------------------------------------
# Failure modes


def small_drive() -> tuple[Stream, Stream, Int64Array]:
    t = np.arange(0.0, 5.0, 0.01)
    f = np.tile([0.0, 0.0, G_MPS2], (len(t), 1))
    q = np.tile([0.0, 0.0, 0.0, 1.0], (len(t), 1))
    fix_t = np.arange(0.5, 5.0, 1.0)
    enu = np.column_stack([10.0 * fix_t, np.zeros_like(fix_t), np.zeros_like(fix_t)])
    return imu_stream(t, f, np.zeros_like(f), q), gnss_stream(fix_t, enu), stamps(t[::5])


def _subset(stream: Stream, rows: slice | FloatArray) -> Stream:
    return dataclasses.replace(stream, t_ns=stream.t_ns[rows], values=stream.values[rows])


def _with_value(stream: Stream, row: int, col: int, value: float) -> Stream:
    values = stream.values.copy()
    values[row, col] = value
    return dataclasses.replace(stream, values=values)


def test_small_drive_runs() -> None:
    imu, gnss, frames = small_drive()
    result = run_ekf(imu, gnss, frames, EkfConfig())
    assert result.fixes_used == 5


@pytest.mark.parametrize(
    ("case", "match"),
    [
        ("no_fix", "has no fix: the EKF needs at least 2 GNSS fixes"),
        ("one_fix", "only 1 fix: the EKF needs at least 2"),
        ("empty_imu", "imu stream is empty"),
        ("nan_imu", r"imu stream has NaN or inf in 1 sample\(s\), first at sample 7 .* 'ay_mps2'"),
        ("nan_gnss", r"gnss stream has NaN or inf .* 'lon_deg': drop those fixes"),
        ("unsorted_imu", "imu stamps are not strictly increasing: sort and de-duplicate"),
        ("unsorted_frames", "frame stamps are not strictly increasing"),
        ("float_stamps", "frame stamps must be int64 nanoseconds"),
        ("standing_car", "never moved faster than EkfConfig.init_min_speed_mps=2.0"),
        ("no_overlap", "every GNSS fix is before the first imu sample"),
        ("short_gnss", "span 0.200 s, less than EkfConfig.init_baseline_s=0.5"),
        ("bad_columns", "imu columns .* must start with"),
    ],
)
def test_bad_input_is_a_source_error_that_says_what_to_do(case: str, match: str) -> None:
    imu, gnss, frames = small_drive()
    if case == "no_fix":
        gnss = _subset(gnss, slice(0, 0))
    elif case == "one_fix":
        gnss = _subset(gnss, slice(0, 1))
    elif case == "empty_imu":
        imu = _subset(imu, slice(0, 0))
    elif case == "nan_imu":
        imu = _with_value(imu, 7, 1, math.nan)
    elif case == "nan_gnss":
        gnss = _with_value(gnss, 2, 1, math.nan)
    elif case == "unsorted_imu":
        imu = dataclasses.replace(imu, t_ns=imu.t_ns[::-1].copy())
    elif case == "unsorted_frames":
        frames = frames[::-1].copy()
    elif case == "float_stamps":
        frames = frames.astype(np.float64)
    elif case == "standing_car":
        gnss = gnss_stream(np.arange(0.5, 5.0, 1.0), np.zeros((5, 3)))
    elif case == "no_overlap":
        imu = _subset(imu, slice(480, 500))  # starts at 4.8 s, after the last fix (4.5 s)
    elif case == "short_gnss":
        gnss = gnss_stream(np.array([0.5, 0.7]), np.array([[0.0, 0, 0], [2.0, 0, 0]]))
    elif case == "bad_columns":
        imu = Stream("imu", imu.t_ns, imu.values[:, :6], ("ax", "ay", "az", "wx", "wy", "wz"))
    with pytest.raises(SourceError, match=match):
        run_ekf(imu, gnss, frames, EkfConfig())


def test_imu_orientation_mode_needs_the_orientation_columns() -> None:
    imu, gnss, frames = small_drive()
    no_q = Stream("imu", imu.t_ns, imu.values[:, :6], IMU_COLUMNS)
    with pytest.raises(SourceError, match=r"needs the IMU columns .* or use attitude='gyro'"):
        run_ekf(no_q, gnss, frames, EkfConfig(attitude="imu_orientation"))
    zero_q = _with_value(_with_value(imu, 3, 9, 0.0), 4, 9, 0.0)
    with pytest.raises(SourceError, match=r"not a unit quaternion in 2 sample\(s\), first at sample 3"):
        run_ekf(zero_q, gnss, frames, EkfConfig(attitude="imu_orientation"))
    nan_q = _with_value(imu, 5, 8, math.nan)
    with pytest.raises(SourceError, match="in column 'qz'"):
        run_ekf(nan_q, gnss, frames, EkfConfig(attitude="imu_orientation"))


def test_an_all_zero_gyro_is_warned_about(caplog: pytest.LogCaptureFixture) -> None:
    imu, gnss, frames = small_drive()
    with caplog.at_level(logging.WARNING, logger="karnet_data.stages.ekf"):
        run_ekf(imu, gnss, frames, EkfConfig())
    assert "the gyro is probably missing" in caplog.text


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("accel_noise_mps2", -0.1, r"EkfConfig.accel_noise_mps2 must be >= 0, got -0.1"),
        ("gnss_sigma_m", 0.0, r"EkfConfig.gnss_sigma_m must be > 0, got 0.0"),
        ("gnss_gap_s", math.nan, r"EkfConfig.gnss_gap_s must be a finite number, got nan"),
        ("gyro_noise_radps", "0.01", r"EkfConfig.gyro_noise_radps must be a finite number"),
        ("attitude", "orientation", r"EkfConfig.attitude must be one of \['gyro', 'imu_orientation'\]"),
        ("orientation_frame", "ned", r"EkfConfig.orientation_frame must be one of"),
        ("orientation_yaw_offset_rad", math.inf, r"orientation_yaw_offset_rad must be a finite"),
    ],
)
def test_bad_config_is_a_config_error_naming_the_field(field: str, value: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        EkfConfig(**{field: value})  # type: ignore[arg-type]


def test_config_round_trips_through_json() -> None:
    cfg = EkfConfig(attitude="imu_orientation", orientation_frame="enu_to_body", accel_noise_mps2=1.0)
    data = config_io.to_dict(cfg)
    assert config_io.from_dict(EkfConfig, data) == cfg
    assert config_io.canonical_json(data) == config_io.canonical_json(config_io.to_dict(cfg))
