"""What a closed-loop policy sees and returns, and the two built-in policies (expert, straight).

The policy sees what a car would: the last `window` heading-up frames (rendered as ingest renders
them), the online EKF's corrected and predicted state at each frame's own time, the newest IMU sample
at each (what the vehicle-frame state needs, `stages.ego`), the CAN speed and a command
(`stages.targets.Command`). A trained policy is `karnet_models.driving.policy.WaypointPolicy`, which
matches `Policy` by structure.
Axes: controls are ROS-convention (steering positive left).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from karnet_data.records import FloatArray, ImageArray, Int64Array


@dataclass(frozen=True)
class Observation:
    frames: list[ImageArray]  # the last `window` frames, oldest first (fewer after a short warm-up)
    t_ns: Int64Array  # (len(frames),) their stamps
    corrected: FloatArray  # (len(frames), 4) online EKF [east, north, v_east, v_north]; NaN before start
    predicted: FloatArray  # (len(frames), 4)
    imu: FloatArray  # (len(frames), 6) the newest IMU sample at each frame (IMU_COLUMNS); NaN before one
    gyro_usable: bool  # the EKF integrates the gyro (stages.ego takes the yaw rate from it)
    speed_mps: float  # CAN
    command: int  # stages.targets.Command
    dt_s: float  # control period


@dataclass(frozen=True)
class Control:
    steering_rad: float  # road-wheel angle, positive left
    accel_mps2: float


class Controls(Protocol):
    """What a policy returns: `Control`, or any object with these (karnet_models.driving.policy)."""

    @property
    def steering_rad(self) -> float: ...

    @property
    def accel_mps2(self) -> float: ...


class Policy(Protocol):
    """Maps an observation to a control. `autopilot` policies leave the ego to highway-env's IDM."""

    name: str
    autopilot: bool

    def reset(self) -> None: ...

    def act(self, obs: Observation) -> Controls: ...


class ExpertPolicy:
    """highway-env's IDM/MOBIL autopilot, the driver of the dataset."""

    name, autopilot = "expert", True

    def reset(self) -> None:
        return None

    def act(self, obs: Observation) -> Control:
        return Control(0.0, 0.0)  # unused: the IDM vehicle drives itself


class StraightPolicy:
    """The wheel held at zero, the speed held by a proportional throttle."""

    name, autopilot = "straight", False

    def __init__(self, speed_mps: float = 8.0) -> None:
        self.speed_mps = speed_mps

    def reset(self) -> None:
        return None

    def act(self, obs: Observation) -> Control:
        return Control(0.0, float(np.clip(self.speed_mps - obs.speed_mps, -3.0, 3.0)))


BUILTIN_POLICIES: dict[str, Callable[[], Policy]] = {"expert": ExpertPolicy, "straight": StraightPolicy}
