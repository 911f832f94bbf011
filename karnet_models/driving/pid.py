"""The authors' PID controller (HemuManju/karnet, way-point-predictor: src/evaluate/controller.py,
agents.PIDCILAgent; CARLA's VehiclePIDController): waypoints in the car's frame -> steering, acceleration.

Lateral: e = the signed angle between the direction of motion (x, in the car's frame) and the
vector to the target waypoint, positive left; u = Kp e + Kd Δe/dt + Ki Σe dt over the last 10 errors,
clipped to [-1, 1], then to ±max_steering and to a change of at most 0.1 per step (as the authors).
Longitudinal: the same PID on the speed error (m/s) with the authors' 1.0 / 0.05 / 0.
Outputs are normalised like CARLA's; `steering_full_rad` and `accel_full_mps2` scale them to the
kinematic car (highway-env's wheel limit π/3; its IDM's maximum acceleration, 5 m/s²).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True)
class PidConfig:
    lateral: tuple[float, float, float] = (1.95, 0.05, 0.2)  # Kp, Ki, Kd (agents.PIDCILAgent)
    longitudinal: tuple[float, float, float] = (1.0, 0.05, 0.0)
    max_throttle: float = 0.75
    max_brake: float = 0.3
    max_steering: float = 0.8
    max_steering_change: float = 0.1  # per step
    steering_full_rad: float = math.pi / 3
    accel_full_mps2: float = 5.0


class _Pid:
    def __init__(self, gains: tuple[float, float, float], dt_s: float) -> None:
        self.kp, self.ki, self.kd = gains
        self.dt_s = dt_s
        self.errors: deque[float] = deque(maxlen=10)

    def step(self, error: float) -> float:
        self.errors.append(error)
        if len(self.errors) >= 2:
            de = (self.errors[-1] - self.errors[-2]) / self.dt_s
            ie = sum(self.errors) * self.dt_s
        else:
            de = ie = 0.0
        return max(-1.0, min(1.0, self.kp * error + self.kd * de + self.ki * ie))


class PidController:
    """State between steps: the error histories and the last steering. dt_s: the control period."""

    def __init__(self, dt_s: float, config: PidConfig | None = None) -> None:
        self.config = config or PidConfig()
        self.lateral = _Pid(self.config.lateral, dt_s)
        self.longitudinal = _Pid(self.config.longitudinal, dt_s)
        self.past_steering = 0.0

    def step(
        self, waypoint_xy: tuple[float, float], target_speed_mps: float, speed_mps: float
    ) -> tuple[float, float]:
        """(steering_rad positive left, accel_mps2) towards a waypoint in the car's frame."""
        c = self.config
        heading_error = math.atan2(waypoint_xy[1], waypoint_xy[0]) if any(waypoint_xy) else 0.0
        steer = self.lateral.step(heading_error)
        steer = max(
            self.past_steering - c.max_steering_change, min(self.past_steering + c.max_steering_change, steer)
        )
        steer = max(-c.max_steering, min(c.max_steering, steer))
        self.past_steering = steer
        a = self.longitudinal.step(target_speed_mps - speed_mps)
        a = min(a, c.max_throttle) if a >= 0 else max(a, -c.max_brake)
        return steer * c.steering_full_rad, a * c.accel_full_mps2
