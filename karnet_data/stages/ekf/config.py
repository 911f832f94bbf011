"""EkfConfig: the filter's noise and initialisation settings, validated once."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from karnet_data.errors import ConfigError

NS_PER_S = 1_000_000_000  # every stamp is int64 nanoseconds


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
