"""What a closed-loop policy sees and returns, and the built-in reference policies.

The policy sees what a car would: the last `window` heading-up frames (rendered as ingest renders
them), each frame's state as the dataset's columns hold it (`stages.observe.FrameState`: the online
EKF's corrected and predicted state and both in the vehicle's frame, from the samples up to that frame),
the CAN speed and a command (`stages.targets.Command`). `expert_plan` is privileged: the simulator's
expert plan from the current state, for the oracle and for DAgger's labels; no trained model reads it.
A trained policy is `karnet_models.driving.policy.WaypointPolicy`, which matches `Policy` by structure.

Reference policies, none of which learns:
- expert: highway-env's IDM/MOBIL autopilot, the dataset's driver (deciding at the camera rate);
- oracle: the expert's lane-centre plan through the same PID as the trained models: the controller's
  own ceiling;
- copycat: the car's current arc extended from its online state (speed and yaw rate), through the PID:
  what "keep doing what you are doing" drives;
- straight: the wheel held at zero, the speed held by a proportional throttle.
Axes: controls are ROS-convention (steering positive left).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from karnet_data.records import FloatArray, ImageArray, Int64Array
from karnet_data.stages.targets import WAYPOINT_HORIZONS_S
from karnet_models.driving.pid import PidConfig, PidController

WAYPOINT_INDEX = 1  # the waypoint the PID steers to, as WaypointPolicy (1.0 s ahead, the authors')
MIN_ARC_SPEED_MPS = 0.5  # below it the arc's curvature is undefined: the copycat goes straight


@dataclass(frozen=True)
class Observation:
    frames: list[ImageArray]  # the last `window` frames, oldest first (fewer after a short warm-up)
    t_ns: Int64Array  # (len(frames),) their stamps
    corrected: FloatArray  # (len(frames), 4) online EKF [east, north, v_east, v_north]; NaN before start
    predicted: FloatArray  # (len(frames), 4)
    ego_corrected: FloatArray  # (len(frames), 4) [speed, a_long, a_lat, yaw rate] (stages.ego)
    ego_predicted: FloatArray  # (len(frames), 4)
    speed_mps: float  # CAN
    command: int  # stages.targets.Command
    dt_s: float  # control period
    expert_plan: FloatArray  # (5,) the expert's [x1, y1, x2, y2, speed ahead] from here: privileged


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


class _Planner:
    """Waypoints in the car's frame through the models' PID; `last_waypoints` for the MCAP recorder."""

    autopilot = False
    name = "planner"

    def __init__(self, pid: PidConfig | None = None) -> None:
        self.pid_config = pid or PidConfig()
        self.pid: PidController | None = None
        self.last_waypoints = np.zeros((len(WAYPOINT_HORIZONS_S), 2))
        self.last_speed_mps = 0.0

    def reset(self) -> None:
        self.pid = None

    def plan(self, obs: Observation) -> tuple[FloatArray, float]:
        raise NotImplementedError

    def act(self, obs: Observation) -> Control:
        if self.pid is None:
            self.pid = PidController(obs.dt_s, self.pid_config)
        self.last_waypoints, self.last_speed_mps = self.plan(obs)
        target = self.last_waypoints[min(WAYPOINT_INDEX, len(self.last_waypoints) - 1)]
        steering, accel = self.pid.step(
            (float(target[0]), float(target[1])), self.last_speed_mps, obs.speed_mps
        )
        return Control(steering, accel)


class OraclePolicy(_Planner):
    """The expert's lane-centre plan from the current state, through the models' PID."""

    name = "oracle"

    def plan(self, obs: Observation) -> tuple[FloatArray, float]:
        return obs.expert_plan[:4].reshape(-1, 2).copy(), float(obs.expert_plan[4])


class CopycatPolicy(_Planner):
    """The car's current arc (online speed and yaw rate) extended to the waypoint horizons, at its speed."""

    name = "copycat"

    def plan(self, obs: Observation) -> tuple[FloatArray, float]:
        speed, yaw_rate = float(obs.ego_corrected[-1, 0]), float(obs.ego_corrected[-1, 3])
        if not (math.isfinite(speed) and math.isfinite(yaw_rate)):
            speed, yaw_rate = obs.speed_mps, 0.0  # no state yet: straight ahead at the CAN speed
        return arc_waypoints(speed, yaw_rate), speed


def arc_waypoints(speed_mps: float, yaw_rate_radps: float) -> FloatArray:
    """(n, 2) points at arc length speed * h on the circle of curvature yaw_rate / speed, x forward."""
    curvature = yaw_rate_radps / speed_mps if speed_mps >= MIN_ARC_SPEED_MPS else 0.0
    out = []
    for h in WAYPOINT_HORIZONS_S:
        s = speed_mps * h
        if abs(curvature) < 1e-9:
            out.append([s, 0.0])
        else:
            out.append([math.sin(curvature * s) / curvature, (1.0 - math.cos(curvature * s)) / curvature])
    return np.asarray(out, np.float64)


BUILTIN_POLICIES: dict[str, Callable[[], Policy]] = {
    "expert": ExpertPolicy,
    "oracle": OraclePolicy,
    "copycat": CopycatPolicy,
    "straight": StraightPolicy,
}
