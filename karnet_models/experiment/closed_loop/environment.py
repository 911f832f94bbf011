"""One closed-loop episode in highway-env: the ingest camera, sensors and state, online, under a policy.

One episode: reset with a seed and start where ingest starts an episode (`rollout.start_episode`: a
random point of the track), warm up under highway-env's IDM autopilot for the same `warmup_s` as ingest
(traffic settles, the online EKF starts; the expert decides at the camera rate, as in the data), then
hand the ego to the policy, which decides at the camera rate (the control is held between frames). The
camera starts `window - 1` frames before the hand-over, so the first decision sees a whole window like
every training window.

What each frame knows comes from `stages.observe.FrameObserver`, the code that makes the dataset's state
columns: the sensors of `sources.highway.sensors` are drawn one sample at a time and fed as they would
arrive (an IMU sample stamped at the end of the step it measures), and the frame's state is asked at its
stamp. The command is the route planner's: the route of an episode is the loop of lanes ahead and asks
for no lane change, so it is FOLLOW throughout, as in the dataset, where LEFT and RIGHT mark the
autopilot's lane changes and a curve is FOLLOW.

The expert stays on board after the hand-over as a shadow (the IDM vehicle, moved to the car's state at
each decision and asked, never driven): `Observation.expert_plan` is its plan from the state the policy
reached (`sources.highway.expert.expert_plan`), what the oracle follows and DAgger labels with; no
trained model reads it. `logged_episode` drives an episode for DAgger: at each decision the expert's own
control with a given probability (the mix), and returns the drive log (`sources.highway.drive_log`):
every step's state and executed control, each frame from the hand-over, and the shadow's decisions,
lane-change side and plans as its labels.

Metrics (from the hand-over): distance_m (path length), route_completion = min(distance / route_m,
1) until a collision, leaving the road or the time limit, mean_speed_mps, collision, offroad.
Axes: controls are ROS-convention (steering positive left); highway-env's are flipped here.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Generator
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from karnet_data.config import to_dict
from karnet_data.records import FloatArray, ImageArray
from karnet_data.sources.highway.drive_log import DriveLog
from karnet_data.sources.highway.expert import Decision, decide, execute, expert_plan
from karnet_data.sources.highway.lanes import lane_change_side
from karnet_data.sources.highway.rollout import (
    START_NS,
    HighwayConfig,
    autopilot,
    decision_step,
    highway_ingest_config,
    make_env,
    render_camera,
    restored_vehicle_classes,
    start_episode,
    trajectory,
)
from karnet_data.sources.highway.sensors import gnss_stream, imu_stream
from karnet_data.stages.ekf import EkfConfig
from karnet_data.stages.observe import FrameObserver, FrameState
from karnet_data.stages.targets import Command
from karnet_models.experiment.closed_loop.policies import Control, Controls, Observation, Policy


@dataclass(frozen=True, kw_only=True)
class DriveConfig:
    highway: HighwayConfig = HighwayConfig()  # ingest's defaults: the same start, warm-up and sensors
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
    # (n, 2) the car's position (highway-env's x, y: m, y down) at each decision from the hand-over, for
    # the track picture (track_picture.py); not in `record()`
    path: FloatArray = field(default_factory=lambda: np.zeros((0, 2)), compare=False, repr=False)

    def record(self) -> dict[str, Any]:
        """The episode's scores as JSON values (results.json's records)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "path"}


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


def logged_episode(
    policy: Policy, config: DriveConfig, seed: int, *, expert_share: float, lineage: dict[str, Any]
) -> tuple[EpisodeResult, DriveLog]:
    """One seeded episode, driven by the policy mixed with the expert (DAgger's mix: at each decision the
    expert's own control with probability `expert_share`, drawn from the episode's seed), and its drive
    log: every step from the reset, the frames from the hand-over, each labelled by the shadow expert."""
    if policy.autopilot:
        raise ValueError(
            "a drive log records a policy's driving; the expert's own episodes are the base recipe"
        )
    policy.reset()
    with restored_vehicle_classes():
        env = make_env(config.highway)
        try:
            episode = _Episode(env.unwrapped, policy, config, seed, expert_share=expert_share, keep_log=True)
            result = episode.run()
        finally:
            env.close()
    return result, episode.drive_log(
        lineage | {"highway": to_dict(config.highway), "expert_share": expert_share}
    )


@dataclass(frozen=True)
class _Frame:
    """One camera frame of the observation window and what was known at its time."""

    t_ns: int
    image: ImageArray
    state: FrameState


class _Episode:
    def __init__(
        self, env: Any, policy: Policy, config: DriveConfig, seed: int, record: Recorder | None = None,
        expert_share: float = 0.0, keep_log: bool = False,
    ) -> None:  # fmt: skip
        hw = config.highway
        self.env, self.policy, self.config, self.seed, self.record = env, policy, config, seed, record
        self.expert_share, self.keep_log = expert_share, keep_log  # keep_log: the frames, for drive_log
        self.mix_rng = np.random.default_rng([seed, 4])  # DAgger's mix: who drives each decision
        start_episode(env, hw, seed)
        self.ego = autopilot(env, np.random.default_rng([seed, 0]), hw)
        self.ego.target_speed = config.expert_speed_mps
        self.expert = self.ego  # the IDM vehicle: the driver until the hand-over, then the shadow
        self.rng = np.random.default_rng([seed, 1])  # sensor noise
        self.dt_s = 1.0 / hw.sim_hz
        self.dt_ns = round(self.dt_s * 1e9)
        self.every = hw.sim_hz // hw.camera_hz
        self.observer = FrameObserver(
            config.ekf, period_s=self.every * self.dt_s, gyro_usable=config.ekf.attitude == "gyro"
        )  # the simulated IMU always has a working gyro
        self.gnss_every = max(1, round(hw.sim_hz / hw.sensors.gnss_hz))
        self.can_every = max(1, round(hw.sim_hz / hw.sensors.can_hz))
        self.log: list[list[float]] = []  # rollout.trajectory's columns, sim axes
        self.frames: deque[_Frame] = deque(maxlen=config.window)
        self.decision: Decision | None = None
        self.plan = np.full(5, np.nan)
        # the drive log's labels (logged_episode): per step the expert's held decision (sim axes) and
        # lane-change side; per frame from the hand-over its step, image and the expert's plan
        self.labels: list[tuple[float, float]] = []
        self.lanes: list[int] = []
        self.logged: list[tuple[int, ImageArray, FloatArray]] = []
        self.expert_decision: Decision | None = None
        self.lane = 0
        self.ended_at: int | None = None  # set when `steps` returns

    def run(self) -> EpisodeResult:
        """The episode under `self.policy`: each observation `steps` yields answered by its control."""
        steps = self.steps()
        try:
            observation = next(steps)
            while True:
                observation = steps.send(self.policy.act(observation))
        except StopIteration as done:
            result: EpisodeResult = done.value
            return result

    def steps(self) -> Generator[Observation, Controls, EpisodeResult]:
        """The episode one decision at a time: yields each observation from the hand-over on, is sent the
        control to hold until the next one (a policy's, or an RL agent's), and returns the result.
        An autopilot policy's episode yields nothing."""
        warmup = round(self.config.highway.warmup_s / self.dt_s)
        limit = warmup + round(self.config.time_limit_s / self.dt_s)
        distance = 0.0
        control: Controls = Control(0.0, 0.0)
        first_frame = warmup - (self.config.window - 1) * self.every  # a full window at the hand-over
        driven = not self.policy.autopilot
        k = 0
        for k in range(limit):
            if k == warmup and driven:
                self.ego = _plain_vehicle(self.env, self.ego)
            ego = self.ego
            state = [*ego.position, ego.heading, ego.speed]
            self._sense(k, state)
            if driven and k >= first_frame and (k - warmup) % self.every == 0:  # the expert needs no camera
                self._observe(k)
                if k >= warmup:
                    self._ask_expert()
                    if self.keep_log:
                        self.logged.append((k, self.frames[-1].image, self.plan.copy()))
                    observation = self._observation(k)
                    control = self._mixed((yield observation))
                    self._record(observation, control)
            self.env.road.act()
            if k < warmup or not driven:
                if self.decision is None or decision_step(k, self.config.highway):
                    self.decision = decide(ego)
                execute(ego, self.decision)  # the expert, at the camera rate as in the data
                label, self.lane = self.decision, lane_change_side(self.env.road, ego)
            else:
                ego.action = {"steering": -control.steering_rad, "acceleration": control.accel_mps2}
                label = self.expert_decision or Decision(0.0, 0.0)
            self.labels.append((label.steering, label.acceleration))
            self.lanes.append(self.lane)
            steering = float(ego.action["steering"])
            self.log.append(
                [*state, steering, float(ego.action["acceleration"]), math.atan(0.5 * math.tan(steering))]
            )
            self.env.road.step(self.dt_s)
            if k >= warmup:
                distance += float(np.hypot(*(ego.position - state[:2])))
            if ego.crashed or not ego.on_road or distance >= self.config.route_m:
                break
        self.ended_at = k + 1  # the step whose state the last one led to: `final_observation`'s
        driven_s = max(k + 1 - warmup, 0) * self.dt_s
        path = np.array(self.log, np.float64).reshape(-1, 7)[warmup :: self.every, :2]
        return EpisodeResult(
            seed=self.seed,
            route_completion=min(distance / self.config.route_m, 1.0),
            distance_m=distance,
            mean_speed_mps=distance / driven_s if driven_s else 0.0,
            collision=bool(self.ego.crashed),
            offroad=bool(not self.ego.on_road),
            duration_s=driven_s,
            path=path,
        )

    def final_observation(self) -> Observation:
        """What the car sees where the episode ended (a crash, off the road, the route's end, the time
        limit), sensed and rendered as every other frame: an RL transition's next observation must be the
        state its action led to, which the generator, having returned, never yields. The window's last
        frame follows the one before it by less than a decision period where the end fell between two."""
        if self.ended_at is None:
            raise RuntimeError("the episode has not ended")
        k, ego = self.ended_at, self.ego
        self._sense(k, [*ego.position, ego.heading, ego.speed])
        self._observe(k)
        self._ask_expert()
        return self._observation(k)

    def _observe(self, k: int) -> None:
        """Render frame k into the window with what is known at its time."""
        t_ns = START_NS + k * self.dt_ns
        image = render_camera(self.env, self.ego, self.config.highway)
        self.frames.append(_Frame(t_ns, image, self.observer.frame(t_ns)))

    def _ask_expert(self) -> None:
        """The shadow expert moved to the car's state and asked for its decision and plan (not driven)."""
        expert, ego, road = self.expert, self.ego, self.env.road
        if expert is not ego:
            expert.position, expert.heading, expert.speed = ego.position.copy(), ego.heading, ego.speed
            expert.on_state_update()
            at = road.vehicles.index(ego)
            road.vehicles[at] = expert  # it must not see the car it shadows as traffic
            try:
                expert.act()
            finally:
                road.vehicles[at] = ego
            expert.timer += self.every * self.dt_s  # its lane-change clock runs while it is not stepped
        self.expert_decision = decide(expert)
        self.plan = expert_plan(road, expert, self.expert_decision)
        self.lane = lane_change_side(road, expert)

    def _observation(self, k: int) -> Observation:
        """What the policy sees at frame k (just observed): the window ending there."""
        frames = list(self.frames)
        states = [f.state for f in frames]
        return Observation(
            frames=[f.image for f in frames],
            t_ns=np.array([f.t_ns for f in frames], np.int64),
            corrected=np.array([s.corrected for s in states]),
            predicted=np.array([s.predicted for s in states]),
            ego_corrected=np.array([s.ego_corrected for s in states]),
            ego_predicted=np.array([s.ego_predicted for s in states]),
            speed_mps=float(self.ego.speed),
            command=int(Command.FOLLOW),  # the route's: see the module docstring
            dt_s=self.every * self.dt_s,
            expert_plan=self.plan.copy(),
        )

    def _mixed(self, control: Controls) -> Controls:
        """DAgger's mix: the expert's own control instead, with probability `expert_share`."""
        if self.expert_share > 0 and self.mix_rng.random() < self.expert_share and self.expert_decision:
            return Control(-self.expert_decision.steering, self.expert_decision.acceleration)
        return control

    def _record(self, obs: Observation, control: Controls) -> None:
        if self.record is not None:
            self.record(
                Step(
                    int(obs.t_ns[-1]), obs.frames[-1], obs.corrected[-1], control, obs.speed_mps, obs.command
                )
            )

    def drive_log(self, lineage: dict[str, Any]) -> DriveLog:
        """The episode as a drive log; an episode that crashed or left the road loses that last step and
        its frame, as `rollout.simulate` drops them."""
        failed = bool(self.ego.crashed or not self.ego.on_road)
        steps = len(self.log) - 1 if failed else len(self.log)
        kept = [f for f in self.logged if f[0] < steps]
        return DriveLog(
            seed=self.seed,
            state=np.array(self.log[:steps], np.float64).reshape(-1, 7),
            decisions=np.array(self.labels[:steps], np.float64).reshape(-1, 2),
            lane_change=np.array(self.lanes[:steps], np.int64),
            frame_steps=np.array([f[0] for f in kept], np.int64),
            frames=[f[1] for f in kept],
            plans=np.array([f[2] for f in kept], np.float64).reshape(-1, 5),
            crashed=failed,
            lineage=lineage,
        )

    def _sense(self, k: int, state: list[float]) -> None:
        """The samples stamped at step k, as ingest draws them: the IMU of step [k-1, k] (complete now that
        step k-1 is driven), and the fix and speed report of the state at k."""
        hw, sensors, t_ns = self.config.highway, self.config.highway.sensors, START_NS + k * self.dt_ns
        now = np.array([[*state, math.nan, math.nan, math.nan]])
        if len(self.log) >= 2:
            rows = trajectory(np.vstack([np.array(self.log[-2:]), now]), hw, self.dt_s)
            self.observer.imu(t_ns, imu_stream(rows, hw.sim_hz, sensors, self.rng).values[0])
        if k % self.gnss_every == 0:
            lla = gnss_stream(trajectory(now, hw, self.dt_s), hw.sim_hz, sensors, self.rng).values[0]
            self.observer.gnss(t_ns, (float(lla[0]), float(lla[1]), float(lla[2])))
        if k % self.can_every == 0:
            self.observer.speed(t_ns, float(state[3]))


def _plain_vehicle(env: Any, ego: Any) -> Any:
    """Swap the IDM ego for a plain kinematic vehicle at the same state: it does what it is told."""
    from highway_env.vehicle.kinematics import Vehicle

    plain = Vehicle(env.road, ego.position.copy(), heading=ego.heading, speed=ego.speed)
    plain.color = ego.color
    plain.action = dict(ego.action)
    env.road.vehicles[env.road.vehicles.index(ego)] = plain
    env.controlled_vehicles = [plain]
    return plain
