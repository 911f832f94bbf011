"""highway-env's autopilot as the expert that labels the data: its decisions, its plan, where it starts.

- Decisions at the camera rate: the IDM/MOBIL vehicle is asked for its action (steering, acceleration)
  right after each camera frame and the action is held until the next frame, as every policy in closed
  loop is. So the label of frame k (the decision made at k) shows in no sensor sample stamped at or
  before k: the IMU of the motion since frame k-1 reflects decision k-1.
- Perturbations are executed, never labelled (DART, Laskey et al. 2017): a steering pulse is added to the
  executed wheel angle, while the label stays the expert's clean decision at the state the pulse led to.
- The expert's plan (`expert_plan`): what it means to do from its state, the oracle of driving targets:
  the centre line of its target lane at the distance its decided acceleration covers in each waypoint
  horizon, in the car's frame (x forward, y left), and the speed it reaches in SPEED_HORIZON_S.
- Starts anywhere on a track (`place_on_track`): a uniformly random point of the road network, so a
  dataset's episodes and the closed loop's hand-overs cover the whole loop.

Axes: highway-env's y points down and its steering is positive to the right; the plan leaves here in
the ROS convention (y left), decisions stay in highway-env's axes for the simulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from karnet_data.records import FloatArray
from karnet_data.stages.targets import EXPERT_PLAN_COLUMNS, SPEED_HORIZON_S, WAYPOINT_HORIZONS_S

MIN_CLEARANCE_M = 20.0  # highway-env's own spacing of vehicles at reset
START_TRIES = 50


@dataclass(frozen=True)
class Decision:
    """The expert's action in highway-env's axes, held for one camera period."""

    steering: float  # road-wheel angle, positive right (highway-env)
    acceleration: float  # m/s²


def decide(ego: Any) -> Decision:
    """The action the IDM vehicle just computed (`road.act()`), before any perturbation."""
    return Decision(float(ego.action["steering"]), float(ego.action["acceleration"]))


def execute(ego: Any, decision: Decision, pulse_rad: float = 0.0) -> None:
    """Drive the held decision for this step, a steering pulse (rad, highway-env's axes) added."""
    ego.action = {"steering": decision.steering + pulse_rad, "acceleration": decision.acceleration}


def expert_plan(road: Any, ego: Any, decision: Decision) -> FloatArray:
    """(len(EXPERT_PLAN_COLUMNS),) waypoints [x1, y1, x2, y2] (m, the car's frame) and the speed ahead."""
    lane_index = ego.target_lane_index
    lane = road.network.get_lane(lane_index)
    s0, _ = lane.local_coordinates(ego.position)
    v, a = float(ego.speed), decision.acceleration
    out = []
    for h in WAYPOINT_HORIZONS_S:
        ahead = max(v * h + 0.5 * a * h * h, 0.0)
        dx, dy = np.asarray(_lane_point(road, lane_index, s0 + ahead)) - ego.position
        c, s = math.cos(ego.heading), math.sin(ego.heading)
        out += [c * dx + s * dy, s * dx - c * dy]  # forward, left (highway-env's y points down)
    out.append(max(v + a * SPEED_HORIZON_S, 0.0))
    plan = np.asarray(out, np.float64)
    if plan.shape != (len(EXPERT_PLAN_COLUMNS),):
        raise ValueError(f"expert plan has {plan.shape}, expected {len(EXPERT_PLAN_COLUMNS)} values")
    return plan


def _lane_point(road: Any, lane_index: Any, s: float) -> Any:
    """The centre of `lane_index` at longitudinal s, continuing onto the next lanes past its end."""
    network = road.network
    lane = network.get_lane(lane_index)
    rng = np.random.RandomState(0)  # next_lane draws among several successors: keep it reproducible
    while s > lane.length:
        s -= lane.length
        lane_index = network.next_lane(lane_index, position=lane.position(lane.length, 0.0), np_random=rng)
        lane = network.get_lane(lane_index)
    return lane.position(s, 0.0)


def place_on_track(env: Any, rng: np.random.Generator) -> bool:
    """Move the ego (before the autopilot takes it) to a uniformly random point of the road network, at
    least MIN_CLEARANCE_M from every other vehicle; False (left where it was) when no such point is found."""
    road, ego = env.road, env.vehicle
    lanes = [
        (a, b, i) for a, ends in road.network.graph.items() for b, ls in ends.items() for i in range(len(ls))
    ]
    lengths = np.array([road.network.get_lane(index).length for index in lanes])
    others = [v.position for v in road.vehicles if v is not ego]
    for _ in range(START_TRIES):
        index = lanes[int(rng.choice(len(lanes), p=lengths / lengths.sum()))]
        lane = road.network.get_lane(index)
        s = float(rng.uniform(0.0, lane.length))
        position = np.asarray(lane.position(s, 0.0), np.float64)
        # highway-env reads a point back by its angle on an arc, which wraps near the end of a long
        # one: keep only points whose lane coordinates read back (the car would be "off road" there)
        readable = abs(float(lane.local_coordinates(position)[0]) - s) < 0.5 and lane.on_lane(position)
        if readable and all(np.linalg.norm(position - p) >= MIN_CLEARANCE_M for p in others):
            ego.position, ego.heading = position, float(lane.heading_at(s))
            ego.lane_index, ego.lane = index, lane
            ego.target_lane_index = index
            return True
    return False
