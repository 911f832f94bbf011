"""One closed-loop episode in highway-env: the ingest camera, sensors and EKF, online, under a policy.

One episode: reset with a seed, warm up under highway-env's IDM autopilot (traffic settles, the online
EKF starts), then hand the ego to the policy at the camera rate (the control is held between frames).
The camera starts `window - 1` frames before the hand-over, so the first decision sees a whole window
like every training window; each frame keeps the online EKF's state at its own time and the newest IMU
sample then (`policies.Observation`). The command is the route planner's: the route of an episode is
the loop of lanes ahead and asks for no lane change, so it is FOLLOW throughout, as in the dataset,
where LEFT and RIGHT mark the autopilot's lane changes and a curve is FOLLOW. Sensors are the highway
source's `sensors.py`, drawn one sample at a time.

Metrics (from the hand-over): distance_m (path length), route_completion = min(distance / route_m,
1) until a collision, leaving the road or the time limit, mean_speed_mps, collision, offroad.
Axes: controls are ROS-convention (steering positive left); highway-env's are flipped here.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from karnet_data.records import FloatArray, ImageArray
from karnet_data.sources.highway.rollout import (
    START_NS,
    HighwayConfig,
    autopilot,
    highway_ingest_config,
    make_env,
    render_camera,
    restored_vehicle_classes,
    trajectory,
)
from karnet_data.sources.highway.sensors import can_streams, gnss_stream, imu_stream
from karnet_data.stages.ekf import EkfConfig, OnlineEkf
from karnet_data.stages.targets import Command
from karnet_models.experiment.closed_loop.policies import Control, Controls, Observation, Policy


@dataclass(frozen=True, kw_only=True)
class DriveConfig:
    highway: HighwayConfig = HighwayConfig(warmup_s=3.0)
    route_m: float = 150.0  # the fixed route length of an episode
    time_limit_s: float = 40.0  # after the hand-over
    window: int = 4  # frames per observation (KARNet's T)
    expert_speed_mps: float = 8.0  # the IDM target speed (the middle of ingest's 4-12 m/s)
    ekf: EkfConfig = field(default_factory=lambda: highway_ingest_config().ekf)


@dataclass(frozen=True)
class Step:
    """One control decision, for a recorder (`eval-drive --mcap`)."""

    t_ns: int
    frame: ImageArray  # the newest camera frame
    corrected: FloatArray  # (4,) the online EKF at the frame; NaN before it started
    control: Controls
    speed_mps: float
    command: int


Recorder = Callable[[Step], None]


@dataclass(frozen=True)
class EpisodeResult:
    seed: int
    route_completion: float
    distance_m: float
    mean_speed_mps: float
    collision: bool
    offroad: bool
    duration_s: float


def run_episode(
    policy: Policy, config: DriveConfig, seed: int, record: Recorder | None = None
) -> EpisodeResult:
    """One seeded episode; the same seed gives the same result. `record` sees every decision."""
    policy.reset()
    with restored_vehicle_classes():
        env = make_env(config.highway)
        try:
            return _Episode(env.unwrapped, policy, config, seed, record).run()
        finally:
            env.close()


@dataclass(frozen=True)
class _Frame:
    """One camera frame of the observation window and what was known at its time."""

    t_ns: int
    image: ImageArray
    corrected: FloatArray  # (4,) the online EKF at t_ns; NaN before it started
    predicted: FloatArray  # (4,)
    imu: FloatArray  # (6,) the newest IMU sample then


class _Episode:
    def __init__(
        self, env: Any, policy: Policy, config: DriveConfig, seed: int, record: Recorder | None = None
    ) -> None:
        hw = config.highway
        self.env, self.policy, self.config, self.seed, self.record = env, policy, config, seed, record
        env.reset(seed=seed % 2**31)
        self.ego = autopilot(env, np.random.default_rng([seed, 0]), hw)
        self.ego.target_speed = config.expert_speed_mps
        self.rng = np.random.default_rng([seed, 1])  # sensor noise
        self.ekf = OnlineEkf(config.ekf)
        self.dt_s = 1.0 / hw.sim_hz
        self.dt_ns = round(self.dt_s * 1e9)
        self.every = hw.sim_hz // hw.camera_hz
        self.gnss_every = max(1, round(hw.sim_hz / hw.sensors.gnss_hz))
        self.can_every = max(1, round(hw.sim_hz / hw.sensors.can_hz))
        self.log: list[list[float]] = []  # rollout._run's columns, sim axes
        self.frames: deque[_Frame] = deque(maxlen=config.window)
        self.last_imu: FloatArray = np.full(6, np.nan)  # the newest sample the EKF has had

    def run(self) -> EpisodeResult:
        warmup = round(self.config.highway.warmup_s / self.dt_s)
        limit = warmup + round(self.config.time_limit_s / self.dt_s)
        distance = 0.0
        control: Controls = Control(0.0, 0.0)
        first_frame = warmup - (self.config.window - 1) * self.every  # a full window at the hand-over
        k = 0
        for k in range(limit):
            if k == warmup and not self.policy.autopilot:
                self.ego = _plain_vehicle(self.env, self.ego)
            frame_due = k >= first_frame and (k - warmup) % self.every == 0
            if frame_due and not self.policy.autopilot:  # the autopilot needs no camera
                self._observe(k)
                if k >= warmup:
                    control = self._decide(k)
            ego = self.ego
            state = [*ego.position, ego.heading, ego.speed]
            self.env.road.act()
            if k >= warmup and not self.policy.autopilot:
                ego.action = {"steering": -control.steering_rad, "acceleration": control.accel_mps2}
            steering = float(ego.action["steering"])
            self.log.append(
                [*state, steering, float(ego.action["acceleration"]), math.atan(0.5 * math.tan(steering))]
            )
            self._sense(k)
            self.env.road.step(self.dt_s)
            if k >= warmup:
                distance += float(np.hypot(*(ego.position - state[:2])))
            if ego.crashed or not ego.on_road or distance >= self.config.route_m:
                break
        driven_s = max(k + 1 - warmup, 0) * self.dt_s
        return EpisodeResult(
            seed=self.seed,
            route_completion=min(distance / self.config.route_m, 1.0),
            distance_m=distance,
            mean_speed_mps=distance / driven_s if driven_s else 0.0,
            collision=bool(self.ego.crashed),
            offroad=bool(not self.ego.on_road),
            duration_s=driven_s,
        )

    def _observe(self, k: int) -> None:
        """Render frame k into the window with what is known at its time."""
        t_ns = START_NS + k * self.dt_ns
        # Each frame keeps the EKF state of its own time, as the dataset's forward pass has it: asked
        # later, the filter would answer with its newer state (it only propagates forward).
        state = self.ekf.state_at(t_ns, self.every * self.dt_s)
        nan = np.full(4, np.nan)
        corrected, predicted = (nan, nan) if state is None else state
        image = render_camera(self.env, self.ego, self.config.highway)
        self.frames.append(_Frame(t_ns, image, corrected, predicted, self.last_imu))

    def _decide(self, k: int) -> Controls:
        """The policy's control from the window ending at frame k (just observed)."""
        t_ns = START_NS + k * self.dt_ns
        frames = list(self.frames)
        obs = Observation(
            frames=[f.image for f in frames],
            t_ns=np.array([f.t_ns for f in frames], np.int64),
            corrected=np.array([f.corrected for f in frames]),
            predicted=np.array([f.predicted for f in frames]),
            imu=np.array([f.imu for f in frames]),
            gyro_usable=self.config.ekf.attitude == "gyro",  # the simulated IMU always has a gyro
            speed_mps=float(self.ego.speed),
            command=int(Command.FOLLOW),  # the route's: see the module docstring
            dt_s=self.every * self.dt_s,
        )
        control = self.policy.act(obs)
        if self.record is not None:
            step = Step(t_ns, obs.frames[-1], obs.corrected[-1], control, obs.speed_mps, obs.command)
            self.record(step)
        return control

    def _sense(self, k: int) -> None:
        """Sample k-1's sensors, complete once step k's action is known (IMU: velocity k-1 -> k)."""
        if k == 0:
            return
        traj = trajectory(np.array(self.log[-2:]), self.config.highway, self.dt_s)
        t_ns = START_NS + (k - 1) * self.dt_ns
        sensors = self.config.highway.sensors
        self.last_imu = imu_stream(traj, self.config.highway.sim_hz, sensors, self.rng).values[0]
        self.ekf.imu(t_ns, self.last_imu)
        if (k - 1) % self.gnss_every == 0:
            lla = gnss_stream(traj, self.config.highway.sim_hz, sensors, self.rng).values[0]
            self.ekf.gnss(t_ns, (float(lla[0]), float(lla[1]), float(lla[2])))
        if (k - 1) % self.can_every == 0:
            speed = can_streams(traj, self.config.highway.sim_hz, sensors)["speed"].values[0, 0]
            self.ekf.speed(t_ns, float(speed))


def _plain_vehicle(env: Any, ego: Any) -> Any:
    """Swap the IDM ego for a plain kinematic vehicle at the same state: it does what it is told."""
    from highway_env.vehicle.kinematics import Vehicle

    plain = Vehicle(env.road, ego.position.copy(), heading=ego.heading, speed=ego.speed)
    plain.color = ego.color
    plain.action = dict(ego.action)
    env.road.vehicles[env.road.vehicles.index(ego)] = plain
    env.controlled_vehicles = [plain]
    return plain
