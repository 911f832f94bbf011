"""The built-in source: highway-env rollouts driven by highway-env's own autopilot.

The ego vehicle is replaced by an IDM/MOBIL vehicle (highway-env's autopilot, like the CARLA autopilot in
the paper), whose target speed is redrawn every few seconds so that it brakes and accelerates; on the
racetrack it also steers through the curves, which fills the nine action classes. Each simulation step
is one IMU sample; every few steps a camera frame is rendered (`view`: highway-env's top-down render,
heading-up or north-up, or a forward pinhole camera on the ego, front_camera.py). Virtual sensors
(`sensors.py`) turn the motion into the same streams a real bag gives, so the sim takes the same path;
one more stream, the ego's lane changes (`lanes.py`), is what the targets' command comes from.

Coordinates: highway-env's y axis points down and its positive steering turns right; everything leaving
this module is east-north-up with positive steering to the left (ROS convention).
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

# pygame must not pick the "dummy" video driver: it renders all-black frames. Set before any import.
if os.environ.get("SDL_VIDEODRIVER", "dummy") == "dummy":
    os.environ["SDL_VIDEODRIVER"] = "offscreen"
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
os.environ["SDL_NO_SIGNAL_HANDLERS"] = "1"  # SDL's own SIGINT/SIGTERM handlers swallowed both signals

import cv2
import numpy as np

from karnet_data.config import from_dict, to_dict
from karnet_data.errors import ConfigError, SourceError
from karnet_data.format.schema import SPLITS
from karnet_data.records import (
    ACCEL_COLUMNS,
    STEERING_COLUMNS,
    CameraFrame,
    DriveSignals,
    FloatArray,
    ImageArray,
    Int64Array,
    SourceFile,
    StampSource,
    Stream,
)
from karnet_data.sources.base import Source
from karnet_data.sources.highway.expert import Decision, decide, execute, expert_plan, place_on_track
from karnet_data.sources.highway.front_camera import FrontCameraConfig, render_front
from karnet_data.sources.highway.lane_search import speed_up_lane_search
from karnet_data.sources.highway.lanes import lane_change_side
from karnet_data.sources.highway.perturb import steering_impulses
from karnet_data.sources.highway.sensors import (
    SensorConfig,
    Trajectory,
    camera_stamps,
    gnss_stream,
    imu_stream,
    speed_stream,
    truth_stream,
)
from karnet_data.sources.highway.topdown import render_gray
from karnet_data.stages.align import AlignConfig, AlignMethod, SignalAlign
from karnet_data.stages.ekf import EkfConfig
from karnet_data.stages.recipe import IngestConfig
from karnet_data.stages.splits import TIME_BLOCKS, SplitConfig, split_method, time_block_splits
from karnet_data.stages.targets import (
    EXPERT_PLAN_COLUMNS,
    EXPERT_PLAN_STREAM,
    LANE_CHANGE_COLUMNS,
    LANE_CHANGE_STREAM,
)

START_NS = 1_767_225_600 * 10**9  # 2026-01-01T00:00:00Z: a fixed clock keeps stamps reproducible
EGO_COLOR = (0, 0, 0)  # black: traffic is light blue; forced so the ego differs in grayscale
HEADING_UP_RENDER_PX = 512  # ego centred; rotated and cropped to the output size


@dataclass(frozen=True, kw_only=True)
class HighwayConfig:
    env_id: str = "racetrack-v0"
    episodes: int = 12
    steps: int = 300  # camera frames per episode (fewer if the ego crashes or leaves the road)
    seed: int = 0
    sim_hz: int = 100  # simulation = IMU rate
    camera_hz: int = 20  # also the expert's decision rate (sources.highway.expert)
    # dropped after reset: traffic settles and the EKF starts (cheap: no rendering); the closed loop hands
    # over after the same warm-up, so its first decision meets a state like a dataset's first frame
    warmup_s: float = 3.0
    # where the ego starts: "track" = a uniformly random point of the road network (closed tracks such
    # as racetrack-v0: the episodes cover the whole loop); "env" = where highway-env puts it (open roads)
    start: Literal["track", "env"] = "track"
    # heading_up / world: highway-env's top-down render (rotated heading-up, or north-up); front: a
    # pinhole camera on the ego (front_camera.py), whose settings are `front`
    view: Literal["heading_up", "world", "front"] = "heading_up"
    image_px: int = 256
    front: FrontCameraConfig | None = None  # view "front" only; None there: the defaults at image_px
    scaling_px_per_m: float = 5.5
    other_vehicles: int = 8
    target_speed_mps: tuple[float, float] = (4.0, 12.0)  # ego target speed redrawn from U(low, high) ...
    target_speed_every_s: tuple[float, float] = (2.0, 5.0)  # ... every U(low, high) seconds
    # peak of the steering impulses added to the executed wheel angle (perturb.py): executed, never
    # labelled (the labels stay the expert's decisions and plans at the states the pulses lead to)
    steering_impulse_rad: float = 0.0
    sensors: SensorConfig = SensorConfig()

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.steps < 1:
            raise ConfigError(f"episodes and steps must be >= 1, got {self.episodes} and {self.steps}")
        if self.sim_hz % self.camera_hz:
            raise ConfigError(f"sim_hz ({self.sim_hz}) must be a multiple of camera_hz ({self.camera_hz})")
        if self.sim_hz % self.sensors.can_hz:
            raise ConfigError(
                f"sim_hz ({self.sim_hz}) must be a multiple of sensors.can_hz ({self.sensors.can_hz})"
            )
        if not 0 <= self.steering_impulse_rad <= 0.5:
            raise ConfigError(f"steering_impulse_rad must be in 0..0.5, got {self.steering_impulse_rad}")
        if not 0 < self.target_speed_mps[0] <= self.target_speed_mps[1]:
            raise ConfigError(f"target_speed_mps must be 0 < low <= high, got {self.target_speed_mps}")
        if self.view != "front" and self.front is not None:
            raise ConfigError(f"front (the forward camera's settings) is for view 'front', not {self.view!r}")
        if self.view == "front" and self.front is None:
            object.__setattr__(self, "front", FrontCameraConfig(image_px=self.image_px))  # recorded whole
        if self.front is not None and self.front.image_px != self.image_px:
            raise ConfigError(
                f"front.image_px ({self.front.image_px}) must equal image_px ({self.image_px}): one frame size"
            )


@dataclass(frozen=True)
class _Rollout:
    trajectory: Trajectory
    frame_steps: np.ndarray  # simulation step of each rendered frame
    frames: list[ImageArray]
    crashed: bool
    lane_change: np.ndarray  # per step: lanes.lane_change_side of the ego after it acted
    decisions: FloatArray  # (steps, 2) the expert's held decision per step: steering, accel (ROS axes)
    plans: FloatArray  # (frames, len(EXPERT_PLAN_COLUMNS)) the expert's plan at each rendered frame


class HighwayDrive:
    """One seeded episode; simulated on first use and kept in memory (a few MB of 256x256 frames)."""

    def __init__(self, config: HighwayConfig, index: int, seed: int) -> None:
        self.config = config
        self.index = index
        self.seed = seed
        self._rollout: _Rollout | None = None
        self._signals: DriveSignals | None = None

    @property
    def drive_id(self) -> str:
        env = self.config.env_id.split("-v")[0]
        return f"{env}-s{self.config.seed}-e{self.index:04d}"

    def source_files(self) -> list[SourceFile]:
        return []

    def cache_key(self) -> dict[str, Any]:
        """What the episode's frames and signals follow from (`build.episode_cache`)."""
        return {"highway": to_dict(self.config), "seed": self.seed, "index": self.index}

    def rollout(self) -> _Rollout:
        if self._rollout is None:
            self._rollout = simulate(self.config, self.seed)
        return self._rollout

    def read_signals(self) -> DriveSignals:
        if self._signals is None:
            self._signals = self._make_signals()
        return self._signals

    def _make_signals(self) -> DriveSignals:
        roll = self.rollout()
        rng = np.random.default_rng([self.seed, 1])  # sensor noise: independent of the traffic
        sensors, sim_hz = self.config.sensors, self.config.sim_hz
        camera_t = camera_stamps(roll.trajectory, roll.frame_steps, sensors, rng)
        streams = {
            "imu": imu_stream(roll.trajectory, sim_hz, sensors, rng),
            "gnss": gnss_stream(roll.trajectory, sim_hz, sensors, rng),
            "speed": speed_stream(roll.trajectory, sim_hz, sensors),
            **_decision_streams(roll, self.config),
            EXPERT_PLAN_STREAM: Stream(
                EXPERT_PLAN_STREAM,
                roll.trajectory.t_ns[roll.frame_steps],
                roll.plans,
                EXPERT_PLAN_COLUMNS,
                StampSource.SIMULATION,
            ),
            LANE_CHANGE_STREAM: Stream(  # the simulator's route and lane changes: the targets' command
                LANE_CHANGE_STREAM,
                roll.trajectory.t_ns.copy(),
                roll.lane_change[:, None].astype(np.float64),
                LANE_CHANGE_COLUMNS,
                StampSource.SIMULATION,
            ),
        }
        return DriveSignals(
            camera_t_ns=camera_t,
            camera_stamp_source=StampSource.SIMULATION,
            streams=streams,
            truth=truth_stream(roll.trajectory, roll.frame_steps, camera_t),
            truth_origin_lla=sensors.origin_lla,
            notes={
                "accel_source": "the expert's decision at each frame (highway-env IDM, held to the next)",
                "steering_source": "the expert's road-wheel angle at each frame; perturbations not labelled",
                "targets_source": "the expert's plan from each frame's state (sources.highway.expert)",
            },
            counts={"crashed_episodes": int(roll.crashed)},
        )

    def input_paths(self) -> tuple[Path, ...]:
        """A simulated episode reads no file."""
        return ()

    def camera_jobs(self) -> None:
        """None: the frames exist only once the episode is simulated, with its signals."""
        return None

    def iter_frames(self) -> Iterator[CameraFrame]:
        roll = self.rollout()
        camera_t = self.read_signals().camera_t_ns
        for t, image in zip(camera_t, roll.frames, strict=True):
            yield CameraFrame(int(t), image)

    def __getstate__(self) -> dict[str, Any]:
        # Workers simulate for themselves: never ship frames between processes.
        return {
            "config": self.config,
            "index": self.index,
            "seed": self.seed,
            "_rollout": None,
            "_signals": None,
        }


def recipe_seeds(config: HighwayConfig) -> list[int]:
    """The seed of each episode of a recipe: children of the recipe's seed, in episode order."""
    children = np.random.SeedSequence(config.seed).spawn(config.episodes)
    return [int(child.generate_state(1)[0]) for child in children]


class HighwaySource:
    name = "highway"

    def __init__(self, config: HighwayConfig) -> None:
        self.config = config

    def drives(self) -> list[HighwayDrive]:
        return [HighwayDrive(self.config, i, seed) for i, seed in enumerate(recipe_seeds(self.config))]

    def describe(self) -> dict[str, Any]:
        described: dict[str, Any] = to_dict(self.config)
        if described["front"] is None:  # a top-down view: its recipe (and id) as before the forward camera
            del described["front"]
        return described


WINDOW_FRAMES = 5  # one training window: T = 4 frames in, the next one predicted


def min_trainable_steps(config: HighwayConfig, split: SplitConfig) -> int:
    """Fewest `steps` per episode that give every split one window of WINDOW_FRAMES frames.

    Split by episode, an episode needs one window; split by time blocks (fewer episodes than
    `split.min_episodes_for_episode_split`), its smallest block (15 % by default) needs one.
    """
    if split_method(config.episodes, split) != TIME_BLOCKS:
        return WINDOW_FRAMES
    wanted = [s for s, f in zip(SPLITS, split.fractions, strict=True) if f > 0]
    dt_ns = 10**9 // config.camera_hz
    for steps in range(WINDOW_FRAMES, 100_000):
        t_ns = np.arange(steps, dtype=np.int64) * dt_ns
        names = time_block_splits(t_ns, (0, int(t_ns[-1])), split)
        if all(names.count(s) >= WINDOW_FRAMES for s in wanted):
            return steps
    raise ConfigError(f"split fractions {split.fractions} leave a split too small for any episode length")


def highway_ingest_config(gnss_sigma_m: float = 1.0) -> IngestConfig:
    """The pipeline settings of the highway recipes (an `IngestConfig`).

    The EKF's noise differs from the defaults for real cars: highway-env's kinematic bicycle turns its
    wheels in steps, so the IMU sees lateral spikes of up to a few hundred m/s² that a 1 m/s² specific-
    force noise absorbs; and its chord-based start heading is off by about √2·σ/(v·T) ≈ 0.2 rad plus
    the sideslip, hence 0.3 rad. Measured on the default recipe: 1.15 m position RMSE with the defaults,
    0.80 m with these.
    """
    ekf = EkfConfig(accel_noise_mps2=1.0, init_yaw_sigma_rad=0.3, gnss_sigma_m=gnss_sigma_m)
    # the labels are the expert's decisions, one per frame at its render time: the nearest is that one
    label = SignalAlign(method=AlignMethod.NEAREST, tolerance_ms=25.0)
    return IngestConfig(ekf=ekf, align=dataclasses.replace(AlignConfig(), steering=label, accel=label))


def source_from_description(described: dict[str, Any], _located: Mapping[str, Path]) -> Source:
    """Rebuild a HighwaySource from its `describe()` output (its factory in `sources.registry`)."""
    fields = {k: v for k, v in described.items() if k != "name"}
    return HighwaySource(from_dict(HighwayConfig, fields, "provenance.source"))


# --- simulation -----------------------------------------------------------------------------------


@contextmanager
def restored_vehicle_classes() -> Iterator[None]:
    """Some envs (intersection-v0) overwrite IDM class parameters for the whole process: undo it."""
    from highway_env.vehicle import behavior, kinematics

    classes = [obj for obj in vars(behavior).values() if isinstance(obj, type)] + [kinematics.Vehicle]
    saved = [(cls, {k: v for k, v in vars(cls).items() if k.isupper()}) for cls in classes]
    try:
        yield
    finally:
        for cls, attrs in saved:
            for key, value in attrs.items():
                setattr(cls, key, value)


def make_env(config: HighwayConfig) -> Any:
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    # gymnasium warns that racetrack-v0 has a v1; v0 is what highway-env 1.x documents and we pin.
    warnings.filterwarnings("ignore", message=r".*is out of date.*")

    side = HEADING_UP_RENDER_PX if config.view == "heading_up" else config.image_px
    env_config = {
        "simulation_frequency": config.sim_hz,
        "policy_frequency": config.sim_hz,
        "other_vehicles": config.other_vehicles,
        "vehicles_count": config.other_vehicles,
        "screen_width": side,
        "screen_height": side,
        "centering_position": [0.5, 0.5],
        "scaling": config.scaling_px_per_m,
        "duration": 10**6,
        "offscreen_rendering": True,
    }
    try:
        return gym.make(config.env_id, render_mode="rgb_array", config=env_config)
    except gym.error.Error as err:
        raise ConfigError(
            f"highway-env has no environment {config.env_id!r} ({err}); try racetrack-v0"
        ) from None


def autopilot(env: Any, rng: np.random.Generator, config: HighwayConfig) -> Any:
    """Swap the ego for highway-env's IDM/MOBIL vehicle at the same state."""
    from highway_env.vehicle.behavior import IDMVehicle

    ego = env.vehicle
    auto = IDMVehicle(
        env.road,
        ego.position.copy(),
        heading=ego.heading,
        speed=ego.speed,
        target_lane_index=ego.lane_index,
        target_speed=float(rng.uniform(*config.target_speed_mps)),
        route=getattr(ego, "route", None),
    )
    auto.color = EGO_COLOR
    env.road.vehicles[env.road.vehicles.index(ego)] = auto
    env.controlled_vehicles = [auto]
    return auto


START_ATTEMPTS = 4  # starts tried for an episode whose ego crashes before its first frame


def simulate(config: HighwayConfig, seed: int) -> _Rollout:
    """Run one episode: record the ego state every step and render every camera step.

    An ego that crashes during the warm-up, before any frame (a start in front of faster traffic),
    starts again elsewhere: the next of START_ATTEMPTS seeded starts, so the episode still has frames
    and the same seed still gives the same episode."""
    with restored_vehicle_classes():
        env = make_env(config)
        try:
            for attempt in range(START_ATTEMPTS):
                rollout = _run(env.unwrapped, config, seed, np.random.default_rng([seed, 0]), attempt)
                if rollout.frames:
                    return rollout
        finally:
            env.close()
    raise SourceError(
        f"highway episode seed {seed}: the ego crashed before its first frame from {START_ATTEMPTS} starts; "
        "try another --seed"
    )


def start_episode(env: Any, config: HighwayConfig, seed: int, attempt: int = 0) -> None:
    """Reset with the episode's seed and, for `start="track"`, move the ego to its seeded start (the
    `attempt`-th one)."""
    env.reset(seed=seed % 2**31)
    speed_up_lane_search(env.road.network)  # the same lanes, ~3x faster (a new network every reset)
    if config.start == "track":
        place_on_track(env, np.random.default_rng([seed, 3] if attempt == 0 else [seed, 3, attempt]))


def decision_step(k: int, config: HighwayConfig) -> bool:
    """Whether the expert decides at step k: at the camera rate, in phase with the frames."""
    return (k - round(config.warmup_s * config.sim_hz)) % (config.sim_hz // config.camera_hz) == 0


def _run(env: Any, config: HighwayConfig, seed: int, rng: np.random.Generator, attempt: int = 0) -> _Rollout:
    start_episode(env, config, seed, attempt)
    ego = autopilot(env, rng, config)
    every = config.sim_hz // config.camera_hz
    warmup = round(config.warmup_s * config.sim_hz)
    total = warmup + config.steps * every
    dt = 1.0 / config.sim_hz
    # x, y, heading, speed, executed steering and acceleration, beta, then the held decision (sim axes)
    log = np.full((total, 9), np.nan)
    lanes = np.zeros(total, np.int8)
    impulses = steering_impulses(
        total, config.sim_hz, config.steering_impulse_rad, np.random.default_rng([seed, 2])
    )
    frame_steps: list[int] = []
    frames: list[ImageArray] = []
    plans: list[FloatArray] = []
    next_change = 0
    crashed = False
    decision: Decision | None = None
    for k in range(total):
        if k >= next_change:
            ego.target_speed = float(rng.uniform(*config.target_speed_mps))
            next_change = k + round(rng.uniform(*config.target_speed_every_s) * config.sim_hz)
        log[k, :4] = (*ego.position, ego.heading, ego.speed)
        frame = render_camera(env, ego, config) if k >= warmup and (k - warmup) % every == 0 else None
        env.road.act()  # what AbstractEnv._simulate does for one step, minus the unused observation
        if decision is None or decision_step(k, config):
            decision = decide(ego)
        plan = expert_plan(env.road, ego, decision) if frame is not None else None
        execute(ego, decision, float(impulses[k]))
        lanes[k] = lane_change_side(env.road, ego)  # the lane it steers to in this step
        env.road.step(dt)
        steering = float(ego.action["steering"])
        log[k, 4:7] = (steering, float(ego.action["acceleration"]), np.arctan(0.5 * np.tan(steering)))
        log[k, 7:] = (decision.steering, decision.acceleration)
        if ego.crashed or not ego.on_road:
            crashed = True
            log, lanes = log[:k], lanes[:k]  # the step that crashed and everything after it are dropped
            break
        if frame is not None and plan is not None:
            frame_steps.append(k)
            frames.append(frame)
            plans.append(plan)
    if len(log) < 3:
        raise SourceError(f"highway episode seed {seed}: the ego crashed immediately; try another --seed")
    steps = np.asarray(frame_steps, np.int64)
    decisions = np.column_stack([-log[:, 7], log[:, 8]])  # ROS axes: steering positive left
    plan_rows = np.array(plans, np.float64) if plans else np.zeros((0, len(EXPERT_PLAN_COLUMNS)))
    return _Rollout(trajectory(log[:, :7], config, dt), steps, frames, crashed, lanes, decisions, plan_rows)


def _decision_streams(roll: _Rollout, config: HighwayConfig) -> dict[str, Stream]:
    """The labels: the expert's steering and acceleration at each of its decisions (one per frame)."""
    k = np.flatnonzero([decision_step(i, config) for i in range(len(roll.decisions))])
    t: Int64Array = roll.trajectory.t_ns[k]
    return {
        "steering": Stream("steering", t, roll.decisions[k, :1], STEERING_COLUMNS, StampSource.SIMULATION),
        "accel": Stream("accel", t, roll.decisions[k, 1:], ACCEL_COLUMNS, StampSource.SIMULATION),
    }


def trajectory(log: np.ndarray, config: HighwayConfig, dt: float) -> Trajectory:
    """Simulator log (y down, steering right-positive) to east-north-up, as the bicycle model moves."""
    x, y, heading, speed, steering, accel, beta = log.T
    half_length = 2.5  # highway-env's Vehicle.LENGTH / 2
    v_sim = speed[:, None] * np.column_stack([np.cos(heading + beta), np.sin(heading + beta)])
    yaw_rate_sim = speed * np.sin(beta) / half_length
    t_ns = START_NS + np.arange(len(log), dtype=np.int64) * round(dt * 1e9)
    return Trajectory(
        t_ns=t_ns,
        east_m=x,
        north_m=-y,
        yaw_rad=-heading,
        velocity_mps=np.column_stack([v_sim[:, 0], -v_sim[:, 1]]),
        yaw_rate_radps=-yaw_rate_sim,
        speed_mps=speed,
        steering_rad=-steering,
        accel_mps2=accel,
    )


def render_camera(env: Any, ego: Any, config: HighwayConfig) -> ImageArray:
    """The ego's camera frame in the recipe's view: (image_px, image_px) uint8 grayscale."""
    if config.front is not None:  # view "front": drawn from the road and vehicles, no render of the env
        return render_front(env.road, ego, config.front)
    gray = render_gray(env)  # env.render()'s pixels in grey, faster
    if not gray.any():
        raise SourceError(
            "highway-env rendered an all-black frame; unset SDL_VIDEODRIVER or set it to 'offscreen'"
        )
    if config.view == "world":
        out: ImageArray = gray
        return out
    # Rotate so the heading points up, ego near the bottom centre (like a forward camera), one warp.
    side = config.image_px
    centre = HEADING_UP_RENDER_PX / 2
    matrix = cv2.getRotationMatrix2D((centre, centre), float(np.degrees(ego.heading)) + 90.0, 1.0)
    matrix[0, 2] -= centre - side / 2
    matrix[1, 2] -= centre - side * 7 / 8
    rotated = cv2.warpAffine(gray, matrix, (side, side), flags=cv2.INTER_LINEAR, borderValue=0)
    return np.asarray(rotated, dtype=np.uint8)
