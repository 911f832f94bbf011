"""Virtual sensors: turn a simulated ego trajectory into the streams a real car would log.

The simulator gives, per simulation step, the ego's planar state in east-north-up metres. From it come
an IMU (specific force in the body frame including gravity, angular rate) at the simulation rate, GNSS
fixes (latitude, longitude, altitude around an origin) at a low rate, and the speed at a CAN-bus rate.
A sample is stamped at the end of the interval it measures (an instant's fix or speed at that instant). All noise is drawn from one seeded generator, so a rollout is reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from karnet_data.errors import ConfigError
from karnet_data.records import (
    GNSS_COLUMNS,
    IMU_COLUMNS,
    SPEED_COLUMNS,
    TRUTH_COLUMNS,
    FloatArray,
    Int64Array,
    StampSource,
    Stream,
)
from karnet_data.stages import geo

GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True, kw_only=True)
class SensorConfig:
    imu_accel_noise_mps2: float = 0.02
    imu_gyro_noise_radps: float = 0.002
    imu_accel_bias_mps2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    imu_gyro_bias_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gnss_hz: float = 1.0  # like the Udacity MKZ's fix
    gnss_sigma_m: float = 1.0  # horizontal, per axis
    gnss_vertical_sigma_m: float = 2.0
    can_hz: int = 50  # steering / acceleration / speed reports
    camera_jitter_ms: float = 0.5  # std of the camera stamp around the render time
    origin_lla: tuple[float, float, float] = (37.3997, -122.1083, 30.0)  # Mountain View, like Udacity

    def __post_init__(self) -> None:
        if not self.gnss_hz > 0:
            raise ConfigError(f"gnss_hz must be > 0, got {self.gnss_hz}")
        if self.camera_jitter_ms < 0 or self.camera_jitter_ms > 10:
            raise ConfigError(f"camera_jitter_ms must be in 0..10, got {self.camera_jitter_ms}")


@dataclass(frozen=True)
class Trajectory:
    """Ego state at each simulation step k (time t0 + k/sim_hz), east-north-up."""

    t_ns: Int64Array  # (K,)
    east_m: FloatArray
    north_m: FloatArray
    yaw_rad: FloatArray  # heading, counter-clockwise from east
    velocity_mps: FloatArray  # (K, 2) world velocity over step k -> k+1
    yaw_rate_radps: FloatArray  # over step k -> k+1
    speed_mps: FloatArray
    steering_rad: FloatArray  # road-wheel angle, positive left
    accel_mps2: FloatArray  # applied longitudinal acceleration


def imu_stream(traj: Trajectory, sim_hz: int, config: SensorConfig, rng: np.random.Generator) -> Stream:
    """Specific force f = Rᵀ(a − g) and angular rate, in the body frame (x forward, y left, z up).

    A sample measures the motion over one step [k, k+1] and is stamped at its end, k+1, as a real IMU
    stamps the interval it integrated. highway-env's kinematic model moves at a constant velocity within
    a step (`velocity_mps[k]`, set by the action taken at k), so the acceleration of step [k, k+1] is the
    change of velocity at its start: (velocity[k] - velocity[k-1]) / dt. A frame rendered at step k (its
    action decided right after it) therefore sees no sample of that action. K trajectory rows give K - 2
    samples, stamped at steps 2 .. K-1.
    """
    dt = 1.0 / sim_hz
    steps = np.arange(1, len(traj.t_ns) - 1)  # the step [k, k+1] each sample measures
    accel_world = (traj.velocity_mps[steps] - traj.velocity_mps[steps - 1]) / dt
    c, s = np.cos(traj.yaw_rad[steps]), np.sin(traj.yaw_rad[steps])
    f_x = c * accel_world[:, 0] + s * accel_world[:, 1]
    f_y = -s * accel_world[:, 0] + c * accel_world[:, 1]
    n = len(steps)
    clean = np.column_stack(
        [f_x, f_y, np.full(n, GRAVITY_MPS2), np.zeros(n), np.zeros(n), traj.yaw_rate_radps[steps]]
    )
    bias = np.array([*config.imu_accel_bias_mps2, *config.imu_gyro_bias_radps])
    sigma = np.array([config.imu_accel_noise_mps2] * 3 + [config.imu_gyro_noise_radps] * 3)
    values = clean + bias + rng.normal(size=clean.shape) * sigma
    return Stream("imu", traj.t_ns[steps + 1].copy(), values, IMU_COLUMNS, StampSource.SIMULATION)


def gnss_stream(traj: Trajectory, sim_hz: int, config: SensorConfig, rng: np.random.Generator) -> Stream:
    """Noisy fixes every 1/gnss_hz seconds, converted to geodetic around the origin."""
    every = max(1, round(sim_hz / config.gnss_hz))
    idx = np.arange(0, len(traj.t_ns), every)
    noise = rng.normal(size=(len(idx), 3)) * [
        config.gnss_sigma_m,
        config.gnss_sigma_m,
        config.gnss_vertical_sigma_m,
    ]
    enu = np.column_stack([traj.east_m[idx], traj.north_m[idx], np.zeros(len(idx))]) + noise
    lla = geo.enu_to_geodetic(enu, config.origin_lla)
    return Stream("gnss", traj.t_ns[idx], lla, GNSS_COLUMNS, StampSource.SIMULATION)


def speed_stream(traj: Trajectory, sim_hz: int, config: SensorConfig) -> Stream:
    """The car's own speed report (CAN): exact, at the CAN rate, the speed at each instant it is sent."""
    every = max(1, round(sim_hz / config.can_hz))
    idx = np.arange(0, len(traj.t_ns), every)
    return Stream("speed", traj.t_ns[idx], traj.speed_mps[idx, None], SPEED_COLUMNS, StampSource.SIMULATION)


def truth_stream(traj: Trajectory, frame_steps: Int64Array, camera_t_ns: Int64Array) -> Stream:
    """Ground truth at each camera frame (the step it was rendered at), keyed by the camera stamp."""
    values = np.column_stack(
        [traj.east_m[frame_steps], traj.north_m[frame_steps], traj.velocity_mps[frame_steps]]
    )
    return Stream("truth", camera_t_ns, values, TRUTH_COLUMNS, StampSource.SIMULATION)


def camera_stamps(
    traj: Trajectory, frame_steps: Int64Array, config: SensorConfig, rng: np.random.Generator
) -> Int64Array:
    """Render time plus Gaussian jitter, as int64 ns (strictly increasing for jitter << frame period)."""
    jitter = np.round(rng.normal(size=len(frame_steps)) * config.camera_jitter_ms * 1e6).astype(np.int64)
    return traj.t_ns[frame_steps] + jitter
