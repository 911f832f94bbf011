"""The closed loop as a Gymnasium environment: the paper's reinforcement-learning setting.

The episode is `environment._Episode` itself (the same start, warm-up, camera, sensors, online EKF and
causal observation as `eval-drive` and the data), driven one decision at a time through its `steps`.
Where it lives: the experiment layer's closed loop (ARCHITECTURE.md), because it drives the simulator;
the models' library never imports it.

- observation: the frozen KARNet's features of the window, z-scored, the vector the waypoint branches
  read (`WaypointPolicy.features`: [l̂_{t+1}, l_t], then the window's states where the KARNet fuses them);
- action: what the waypoint network outputs, scaled to [-1, 1] (`ACTION_LOW`..`ACTION_HIGH`): two
  waypoints in the car's frame (m) and the target speed (m/s), through the same PID as every policy;
- reward: the paper's, r = 200 r_collision + v_lon + 10 (S / S_des) r_fast + 40 r_out - 5 alpha^2
  + 0.2 r_lat - 0.1, with r_collision, r_fast (faster than S_des = 30 km/h), r_out in {0, -1}, v_lon the
  speed along the direction to the expert's next lane-centre waypoint, alpha the steering angle (rad)
  and r_lat = -|alpha| v^2 (the paper writes alpha v^2; as a penalty on lateral load it is negative).
  Each term is in `info["reward_terms"]`;
- termination: a collision or leaving the road (the paper's out of lane) ends the episode; the route's
  end or the time limit truncate it. The last step's observation is the state the episode ended in
  (`_Episode.final_observation`), what a truncated transition bootstraps from.

Each reset draws the episode's seed from the environment's generator (`reset(seed=...)`), through a
stream of its own (`RL_STREAM`), so no training episode is an evaluation episode of `eval-drive`; an
episode the expert ends in its warm-up is replaced by the next draw. `reset(options={"episode_seed": s})`
starts evaluation episode s, or raises HandoverNotReached where its warm-up ended it.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt
import torch
from gymnasium import spaces

from karnet_data.records import FloatArray
from karnet_data.sources.highway.rollout import make_env, restored_vehicle_classes
from karnet_models.driving.pid import PidConfig, PidController
from karnet_models.driving.policy import WaypointPolicy
from karnet_models.driving.waypoints import WaypointNet
from karnet_models.experiment.closed_loop.environment import DriveConfig, EpisodeResult, _Episode
from karnet_models.experiment.closed_loop.policies import WAYPOINT_INDEX, Control, Controls, Observation

RL_STREAM = 0x726C  # "rl": the seeds of RL episodes, disjoint from evaluation and dataset seeds
# the action's physical range: wp1 x, y; wp2 x, y (m, the car's frame, x forward, y left); speed (m/s)
ACTION_LOW = np.array([0.0, -6.0, 0.0, -12.0, 0.0])
ACTION_HIGH = np.array([15.0, 6.0, 30.0, 12.0, 15.0])

# what a residual agent may correct (indices into the action): everything, or the target speed alone
# (the waypoints, so the steering, stay the imitation network's)
CORRECTED: dict[str, tuple[int, ...]] = {"all": (0, 1, 2, 3, 4), "speed": (4,)}
TERMS = ("collision", "v_lon", "fast", "out", "steering", "lateral", "step")  # reward_terms' keys
SUM_KEYS = tuple(f"sum_{name}" for name in TERMS)  # an episode's totals, in its last step's info
Vector = npt.NDArray[np.float32]
Features = Callable[[Observation], npt.ArrayLike]


Base = Callable[[Vector, int], Vector]  # (observation, the route's command) -> a [-1, 1] action


def policy_features(policy: WaypointPolicy) -> Features:
    """The observation of a waypoint policy's frozen KARNet: the features its branches read, z-scored
    by the waypoint network's own train-split scaling (an MLP learns badly from raw latents)."""
    net = policy.net
    return lambda obs: ((policy.features(obs) - net.feature_mean) / net.feature_std).cpu().numpy()


def imitation_action(net: WaypointNet) -> Base:
    """The waypoint network's action read from an observation (the features `policy_features` z-scored),
    without computing the KARNet's features again: what a residual agent's correction is added to."""

    @torch.no_grad()
    def act(observation: Vector, command: int) -> Vector:
        z = torch.as_tensor(observation, device=net.feature_mean.device)[None]
        waypoints, speed = net(
            z * net.feature_std + net.feature_mean, torch.tensor([command], device=z.device)
        )
        return unscaled_action(waypoints[0].cpu().numpy(), float(speed[0])).astype(np.float32)

    return act


@dataclass(frozen=True, kw_only=True)
class RewardConfig:
    desired_speed_mps: float = 30.0 / 3.6  # S_des
    collision: float = 200.0
    fast: float = 10.0
    out: float = 40.0
    steering: float = 5.0
    lateral: float = 0.2
    step: float = 0.1


def reward_terms(
    *, speed: float, v_lon: float, steering: float, collision: bool, out: bool, config: RewardConfig
) -> dict[str, float]:
    """The paper's reward, term by term (their sum is the step's reward)."""
    return {
        "collision": -config.collision if collision else 0.0,
        "v_lon": v_lon,
        "fast": -config.fast * speed / config.desired_speed_mps if speed > config.desired_speed_mps else 0.0,
        "out": -config.out if out else 0.0,
        "steering": -config.steering * steering**2,
        "lateral": -config.lateral * abs(steering) * speed**2,
        "step": -config.step,
    }


def scaled_action(action: FloatArray) -> tuple[FloatArray, float]:
    """[-1, 1]^5 to (2, 2) waypoints (m) and a target speed (m/s)."""
    physical = ACTION_LOW + (np.clip(action, -1.0, 1.0) + 1.0) / 2.0 * (ACTION_HIGH - ACTION_LOW)
    return physical[:4].reshape(2, 2), float(physical[4])


def unscaled_action(waypoints: FloatArray, speed: float) -> FloatArray:
    """The inverse of `scaled_action`: a waypoint network's output as an action (clipped to the range)."""
    physical = np.append(np.asarray(waypoints, np.float64).reshape(-1)[:4], speed)
    return np.asarray(np.clip(2.0 * (physical - ACTION_LOW) / (ACTION_HIGH - ACTION_LOW) - 1.0, -1.0, 1.0))


START_ATTEMPTS = 8  # training episodes drawn in a row before a reset gives up


class HandoverNotReached(Exception):
    """The episode ended (the expert crashed or left the road) in the warm-up, before the hand-over: no
    decision was the agent's. eval-drive scores such an episode 0 for every policy; so does `evaluate`."""

    def __init__(self, result: EpisodeResult) -> None:
        super().__init__(f"episode {result.seed} ended before the hand-over")
        self.result = result


class _Agent:
    """The policy slot of an episode the environment drives: its controls come from `step`."""

    name, autopilot = "rl", False

    def reset(self) -> None:
        return None

    def act(self, obs: Observation) -> Control:
        raise RuntimeError("an RL episode is driven through DriveEnv.step")


class DriveEnv(gym.Env[Vector, Vector]):
    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (Gymnasium's class attribute)

    def __init__(
        self,
        features: Features,
        width: int,
        config: DriveConfig,
        *,
        reward: RewardConfig | None = None,
        pid: PidConfig | None = None,
    ) -> None:
        self.features, self.config = features, config
        self.reward_config, self.pid_config = reward or RewardConfig(), pid or PidConfig()
        self.observation_space = spaces.Box(-np.inf, np.inf, (width,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (len(ACTION_LOW),), np.float32)
        self._stack = contextlib.ExitStack()
        self._episode: _Episode | None = None
        self._steps: Generator[Observation, Controls, EpisodeResult] | None = None
        self._obs: Observation | None = None
        self._pid: PidController | None = None
        self._sums = dict.fromkeys(TERMS, 0.0)
        self._restore: dict[str, Any] | None = None  # a generator state for the next reset (`restore_rng`)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Vector, dict[str, Any]]:
        super().reset(seed=seed)
        if self._restore is not None:
            generator = np.random.Generator(np.random.PCG64())
            generator.bit_generator.state = self._restore
            self.np_random, self._restore = generator, None
        forced = options.get("episode_seed") if options else None  # an evaluation episode, by its seed
        for _ in range(START_ATTEMPTS):
            draw = int(self.np_random.integers(2**32))
            episode_seed = int(np.random.SeedSequence([RL_STREAM, draw]).generate_state(1)[0])
            try:
                observation = self._start(episode_seed if forced is None else int(forced))
            except HandoverNotReached:
                if forced is not None:
                    raise
                continue  # the expert left the road in the warm-up: another training episode
            return observation, {"episode_seed": episode_seed if forced is None else int(forced)}
        raise RuntimeError(f"{START_ATTEMPTS} episodes in a row ended before the hand-over")

    def _start(self, episode_seed: int) -> Vector:
        """A new episode up to its hand-over; HandoverNotReached where the warm-up ended it."""
        self._end()
        self._sums = dict.fromkeys(TERMS, 0.0)
        self._stack.enter_context(restored_vehicle_classes())
        env = make_env(self.config.highway)
        self._stack.callback(env.close)
        self._episode = _Episode(env.unwrapped, _Agent(), self.config, episode_seed)
        self._steps = self._episode.steps()
        try:
            self._obs = next(self._steps)
        except StopIteration as stop:
            self._end()
            raise HandoverNotReached(stop.value) from None
        self._pid = PidController(self._obs.dt_s, self.pid_config)
        return self._vector(self._obs)

    def step(self, action: Vector) -> tuple[Vector, float, bool, bool, dict[str, Any]]:
        if self._steps is None or self._obs is None or self._pid is None or self._episode is None:
            raise RuntimeError("call reset() before step()")
        waypoints, speed = scaled_action(np.asarray(action, np.float64))
        target = waypoints[min(WAYPOINT_INDEX, len(waypoints) - 1)]
        steering, accel = self._pid.step((float(target[0]), float(target[1])), speed, self._obs.speed_mps)
        heading = self._obs.expert_plan[:2]  # the route's direction: the expert's next waypoint
        done: EpisodeResult | None = None
        try:
            self._obs = self._steps.send(Control(steering, accel))
        except StopIteration as stop:
            done = stop.value
            self._obs = self._episode.final_observation()  # not the one before: the state it led to
        ego = self._episode.ego
        norm = float(np.hypot(*heading))
        v_lon = float(ego.speed) * float(heading[0]) / norm if norm > 1e-6 and math.isfinite(norm) else 0.0
        collision, out = bool(ego.crashed), bool(not ego.on_road)
        terms = reward_terms(
            speed=float(ego.speed), v_lon=v_lon, steering=steering, collision=collision, out=out,
            config=self.reward_config,
        )  # fmt: skip
        terminated = collision or out
        info: dict[str, Any] = {"reward_terms": terms}
        self._sums = {name: self._sums[name] + value for name, value in terms.items()}
        if done is not None:  # the episode's totals, per term (Monitor's info_keywords: SUM_KEYS)
            info["episode_result"] = done.record()
            info |= {f"sum_{name}": value for name, value in self._sums.items()}
        return (
            self._vector(self._obs),
            float(sum(terms.values())),
            terminated,
            done is not None and not terminated,
            info,
        )

    def rng_state(self) -> dict[str, Any]:
        """The state of the generator the training episodes' seeds are drawn from (JSON-ready)."""
        return dict(self.np_random.bit_generator.state)

    def restore_rng(self, state: dict[str, Any]) -> None:
        """Draw the training episodes from the next reset on where `rng_state` left off (a resumed run).
        Applied at that reset, after its seed: a loaded SB3 agent seeds its environment's first reset
        with the run's seed, which would otherwise replay the first episodes."""
        self._restore = state

    @property
    def observation(self) -> Observation:
        """What the car sees now: the last observation (`reset` or `step` made it)."""
        if self._obs is None:
            raise RuntimeError("call reset() first")
        return self._obs

    def close(self) -> None:
        self._end()

    def _end(self) -> None:
        if self._steps is not None:
            self._steps.close()
        self._steps = self._obs = self._pid = self._episode = None
        self._stack.close()
        self._stack = contextlib.ExitStack()

    def _vector(self, obs: Observation) -> Vector:
        return np.asarray(self.features(obs), np.float32).reshape(-1)


class ResidualAction(gym.Wrapper[Vector, Vector, Vector, Vector]):
    """The agent's action as a correction of a base policy's (residual policy learning, Silver et al.
    2018): the action driven is clip(base(observation) + scale x correction) in [-1, 1], so a zero
    correction drives the base, and no correction moves an action by more than `scale`: the agent
    explores and learns near the imitation policy instead of wherever a young critic points.
    `components` (indices into the action, `CORRECTED`) are what the agent corrects, its own action
    one entry each; the others are the base's."""

    def __init__(
        self, env: DriveEnv, base: Base, scale: float, components: tuple[int, ...] = CORRECTED["all"]
    ) -> None:
        super().__init__(env)
        self.drive, self.base, self.scale, self.components = env, base, scale, list(components)
        self.action_space = spaces.Box(-1.0, 1.0, (len(components),), np.float32)
        self._last: Vector | None = None

    def zero(self) -> Vector:
        """The correction that drives the base itself."""
        return np.zeros(len(self.components), np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Vector, dict[str, Any]]:
        self._last, info = self.env.reset(seed=seed, options=options)
        return self._last, info

    def step(self, action: Vector) -> tuple[Vector, float, bool, bool, dict[str, Any]]:
        if self._last is None:
            raise RuntimeError("call reset() before step()")
        driven = self.base(self._last, self.drive.observation.command).copy()
        driven[self.components] += self.scale * np.asarray(action, np.float32)
        driven = np.clip(driven, -1.0, 1.0)
        self._last, reward, terminated, truncated, info = self.drive.step(driven.astype(np.float32))
        return self._last, reward, terminated, truncated, info | {"driven_action": driven}
