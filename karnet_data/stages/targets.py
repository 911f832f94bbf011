"""Driving targets per frame: future waypoints in the car's own frame, the speed ahead, a command.

Definitions (recorded in the data card):
- pose at frame k: the EKF position p_k and heading ψ_k = atan2(v_north, v_east) of the EKF velocity
  (the direction of motion, as the authors' "moving_direction"; the filter's orientation is not kept
  per frame).
- `waypoints`: [x1, y1, x2, y2], the EKF position at t_k + h for h in WAYPOINT_HORIZONS_S, linearly
  interpolated between frames and expressed in the frame of pose k (x forward, y left, metres).
  Two waypoints like the authors' n_waypoints: 2; 0.5 s and 1.0 s span 2-12 m at highway-env's
  4-12 m/s, about the authors' CARLA waypoint spacing at 20 km/h.
- `speed_ahead_mps`: |v| of the EKF at t_k + SPEED_HORIZON_S.
- `command`: the conditional-imitation-learning command over the next COMMAND_HORIZON_S, by one of two
  rules:
  - from the simulator's lane changes, where the source gives a LANE_CHANGE_STREAM (highway-env): LEFT
    or RIGHT as the first sample in [t_k, t_k + H] where the ego's target lane lies to that side of it
    (the planner has decided a lane change), else FOLLOW; curves are FOLLOW (the lane goes there);
  - from the heading change, for real drives: Δψ = wrap(ψ(t_k + H) - ψ_k) > COMMAND_TURN_RAD -> LEFT,
    < -COMMAND_TURN_RAD -> RIGHT, else FOLLOW.
  STRAIGHT (going straight through a junction) needs a map with junctions: neither rule derives it, and
  on a highway it has no meaning.
Frames whose horizon runs past the last frame of the episode get NaN (null in the shard): never zero.

A source that can ask its expert (highway-env, `EXPERT_PLAN_STREAM`) gives the waypoints and the speed
ahead instead: what the expert plans from the frame's own state (sources.highway.expert), so a frame
the car drifted into under a perturbation is labelled with the way back, not with the drift.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

from karnet_data.records import FloatArray, Int64Array, Stream

WAYPOINT_HORIZONS_S = (0.5, 1.0)
SPEED_HORIZON_S = 0.5
COMMAND_HORIZON_S = 1.0
COMMAND_TURN_RAD = 0.2  # ~11°: a racetrack curve turns 0.3-0.8 rad per second, a lane change < 0.15
NO_COMMAND = -1  # in memory only: the horizon runs past the episode; stored as null
LANE_CHANGE_STREAM = "lane_change"  # a source's per-step lane-change side (highway-env's rollouts)
LANE_CHANGE_COLUMNS = ("side",)  # +1: the target lane lies left, -1: right, 0: keeping the lane
# A simulator's expert plan at each frame (sources.highway.expert): waypoints and speed ahead it means to
# drive from the frame's state, the targets of a source that can ask its expert.
EXPERT_PLAN_STREAM = "expert_plan"
EXPERT_PLAN_COLUMNS = ("wp1_x_m", "wp1_y_m", "wp2_x_m", "wp2_y_m", "speed_ahead_mps")


class Command(IntEnum):
    """The four branches of the waypoint network (the authors' CARLA commands, renumbered)."""

    FOLLOW = 0
    LEFT = 1
    RIGHT = 2
    STRAIGHT = 3


@dataclass(frozen=True)
class Targets:
    waypoints: FloatArray  # (N, 2 * len(WAYPOINT_HORIZONS_S)); NaN rows past the end
    speed_ahead_mps: FloatArray  # (N,)
    command: np.ndarray  # (N,) int8, NO_COMMAND past the end

    def row(self, k: int) -> dict[str, Any]:
        """Frame k's shard values; null where the horizon runs past the episode."""
        wp = self.waypoints[k]
        speed = float(self.speed_ahead_mps[k])
        command = int(self.command[k])
        return {
            "waypoints": None if np.isnan(wp).any() else wp.tolist(),
            "speed_ahead_mps": None if np.isnan(speed) else speed,
            "command": None if command == NO_COMMAND else command,
        }


def to_ego_frame(points_enu: FloatArray, origin_enu: FloatArray, heading_rad: FloatArray) -> FloatArray:
    """(N, 2) ENU points into the frames at `origin_enu` (N, 2) heading `heading_rad` (N,)."""
    d = points_enu - origin_enu
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    out: FloatArray = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
    return out


def command_from_heading_change(delta_rad: FloatArray) -> np.ndarray:
    """Δψ (rad, left positive) -> Command; NaN -> NO_COMMAND."""
    out = np.full(len(delta_rad), int(Command.FOLLOW), np.int8)
    out[delta_rad > COMMAND_TURN_RAD] = Command.LEFT
    out[delta_rad < -COMMAND_TURN_RAD] = Command.RIGHT
    out[np.isnan(delta_rad)] = NO_COMMAND
    return out


def command_from_lane_changes(t_ns: Int64Array, lane_change: Stream) -> np.ndarray:
    """Per frame stamp: the side of the first lane change in [t, t + COMMAND_HORIZON_S], else FOLLOW;
    NO_COMMAND where the horizon runs past the last frame (as for the other targets)."""
    t = np.asarray(t_ns, np.int64)
    horizon_ns = round(COMMAND_HORIZON_S * 1e9)
    side = lane_change.column(LANE_CHANGE_COLUMNS[0])
    changing = np.flatnonzero(side != 0)
    at = lane_change.t_ns[changing]
    first = np.searchsorted(at, t, side="left")  # the first changing sample at or after each frame
    found = first < len(at)
    found[found] &= at[first[found]] <= t[found] + horizon_ns
    out = np.full(len(t), int(Command.FOLLOW), np.int8)
    chosen = side[changing[first[found]]]
    out[np.flatnonzero(found)] = np.where(chosen > 0, int(Command.LEFT), int(Command.RIGHT))
    if len(t):
        out[t + horizon_ns > t[-1]] = NO_COMMAND
    return out


def driving_targets(
    t_ns: Int64Array, state: FloatArray, lane_change: Stream | None = None, plan: Stream | None = None
) -> Targets:
    """Targets of one episode's frames from their EKF state (N, 4) [east, north, v_east, v_north], or
    from the expert's `plan` (EXPERT_PLAN_STREAM) where the source gives one; the command from
    `lane_change` (LANE_CHANGE_STREAM) where the source gives one, else from heading."""
    t_s = (np.asarray(t_ns, np.int64) - int(t_ns[0])) / 1e9 if len(t_ns) else np.zeros(0)
    heading = np.arctan2(state[:, 3], state[:, 2])
    unwrapped = np.unwrap(heading)  # frames are 50 ms apart: no turn of pi between two of them
    if plan is not None:
        waypoints, speed = _planned(t_ns, plan)
    else:
        waypoints, speed = _driven(t_s, state, heading)
    if lane_change is not None:
        return Targets(waypoints, speed, command_from_lane_changes(t_ns, lane_change))
    delta = _ahead(t_s, unwrapped, COMMAND_HORIZON_S) - unwrapped
    return Targets(waypoints, speed, command_from_heading_change(delta))


def _driven(t_s: FloatArray, state: FloatArray, heading: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Waypoints and speed ahead from the path the EKF says the car drove."""
    columns = []
    for h in WAYPOINT_HORIZONS_S:
        future = np.column_stack([_ahead(t_s, state[:, i], h) for i in (0, 1)])
        columns.append(to_ego_frame(future, state[:, :2], heading))
    waypoints = np.hstack(columns)
    waypoints[np.isnan(waypoints).any(axis=1)] = np.nan  # a target is whole or null
    speed = np.hypot(_ahead(t_s, state[:, 2], SPEED_HORIZON_S), _ahead(t_s, state[:, 3], SPEED_HORIZON_S))
    return waypoints, speed


def _planned(t_ns: Int64Array, plan: Stream) -> tuple[FloatArray, FloatArray]:
    """The plan made at each frame: its sample nearest the frame stamp, NaN where none lies within a
    quarter of the shortest frame interval (a frame of a plan sampled at other times)."""
    t = np.asarray(t_ns, np.int64)
    n = len(t)
    out = np.full((n, len(EXPERT_PLAN_COLUMNS)), np.nan)
    if n == 0 or len(plan) == 0:
        return out[:, :4], out[:, 4]
    tolerance = int(np.min(np.diff(t))) // 4 if n > 1 else 10**9
    after = np.clip(np.searchsorted(plan.t_ns, t), 0, len(plan) - 1)
    before = np.clip(after - 1, 0, len(plan) - 1)
    nearest = np.where(np.abs(plan.t_ns[after] - t) <= np.abs(plan.t_ns[before] - t), after, before)
    close = np.abs(plan.t_ns[nearest] - t) <= tolerance
    out[close] = plan.values[nearest[close]]
    return out[:, :4], out[:, 4]


def _ahead(t_s: FloatArray, values: FloatArray, horizon_s: float) -> FloatArray:
    """values at t + horizon, linear between frames; NaN past the last frame."""
    if len(t_s) == 0:
        return np.zeros(0)
    target = t_s + horizon_s
    out: FloatArray = np.interp(target, t_s, values)
    out[target > t_s[-1] + 1e-9] = np.nan
    return out
