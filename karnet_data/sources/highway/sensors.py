"""Virtual sensors: turn a simulated ego trajectory into the streams a real car would log.

The simulator gives, per simulation step, the ego's planar state in east-north-up metres. From it come
an IMU (specific force in the body frame including gravity, angular rate) at the simulation rate, GNSS
fixes (latitude, longitude, altitude around an origin) at a low rate, and steering, acceleration and
speed at a CAN-bus rate. All noise is drawn from one seeded generator, so a rollout is reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from karnet_data.errors import ConfigError
from karnet_data.records import (
    ACCEL_COLUMNS,
    GNSS_COLUMNS,
    IMU_COLUMNS,
    SPEED_COLUMNS,
    STEERING_COLUMNS,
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
    """Specific force f = Rᵀ(a − g) and angular rate, in the body frame (x forward, y left, z up)."""
    dt = 1.0 / sim_hz
    accel_world = np.zeros_like(traj.velocity_mps)
    accel_world[:-1] = np.diff(traj.velocity_mps, axis=0) / dt
    accel_world[-1] = accel_world[-2] if len(accel_world) > 1 else 0.0
    c, s = np.cos(traj.yaw_rad), np.sin(traj.yaw_rad)
    f_x = c * accel_world[:, 0] + s * accel_world[:, 1]
    f_y = -s * accel_world[:, 0] + c * accel_world[:, 1]
    f_z = np.full(len(c), GRAVITY_MPS2)
    n = len(traj.t_ns)
    clean = np.column_stack([f_x, f_y, f_z, np.zeros(n), np.zeros(n), traj.yaw_rate_radps])
    bias = np.array([*config.imu_accel_bias_mps2, *config.imu_gyro_bias_radps])
    sigma = np.array([config.imu_accel_noise_mps2] * 3 + [config.imu_gyro_noise_radps] * 3)
    values = clean + bias + rng.normal(size=clean.shape) * sigma
    return Stream("imu", traj.t_ns.copy(), values, IMU_COLUMNS, StampSource.SIMULATION)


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


def can_streams(traj: Trajectory, sim_hz: int, config: SensorConfig) -> dict[str, Stream]:
    """Steering, acceleration and speed as the car's own reports: exact, at the CAN rate."""
    every = max(1, round(sim_hz / config.can_hz))
    idx = np.arange(0, len(traj.t_ns), every)
    t = traj.t_ns[idx]

    def stream(name: str, values: FloatArray, columns: tuple[str, ...]) -> Stream:
        return Stream(name, t, values[idx, None], columns, StampSource.SIMULATION)

    return {
        "steering": stream("steering", traj.steering_rad, STEERING_COLUMNS),
        "accel": stream("accel", traj.accel_mps2, ACCEL_COLUMNS),
        "speed": stream("speed", traj.speed_mps, SPEED_COLUMNS),
    }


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
