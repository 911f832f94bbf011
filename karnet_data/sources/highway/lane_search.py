"""The lane closest to a position, the one highway-env finds, in a fraction of its time.

highway-env asks `RoadNetwork.get_closest_lane_index` for every vehicle at every simulation step (100 Hz,
nine vehicles) and answers with a Python loop of numpy scalar operations over every lane of the track:
about a quarter of a closed-loop episode's time. `speed_up_lane_search` gives a network a search that
first measures every straight and circular lane in plain Python floats (no numpy call per lane), then
lets highway-env's own `distance_with_heading` decide between the lanes within `MARGIN` of the nearest,
in the network's order. These distances differ from highway-env's by rounding only (~1e-12 m), far below
`MARGIN`, so the lane picked, ties included, is always the one highway-env would pick, and every
episode stays the same to the byte. Lanes of other kinds (sine lanes) are always decided by
highway-env's code.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

MARGIN = 1e-6  # m (and rad): lanes this close to the nearest bound are decided by highway-env's code


@dataclass(frozen=True)
class _Lanes:
    """The network's lanes in highway-env's search order, each with the geometry of its kind."""

    indexes: list[tuple[str, str, int]]
    lanes: list[Any]
    # per lane: ("straight", x0, y0, ux, uy, lx, ly, heading, length),
    # ("circular", cx, cy, radius, start phase, direction, length) or ("other",)
    shapes: list[tuple[Any, ...]]


def speed_up_lane_search(network: Any) -> None:
    """Give `network` (a highway-env RoadNetwork, once built) the faster search. Its lanes are read now:
    call again after the network changes (highway-env builds a new one at every reset and changes none
    after). A network class with a search of its own (PartitionedRoadNetwork) keeps it."""
    from highway_env.road.road import RoadNetwork

    if type(network).get_closest_lane_index is RoadNetwork.get_closest_lane_index:
        network.get_closest_lane_index = _Search(_collect(network))


@dataclass(frozen=True)
class _Search:
    """The installed search: a module-level class, so that a network holding it still pickles."""

    lanes: _Lanes

    def __call__(self, position: np.ndarray, heading: float | None = None) -> tuple[str, str, int]:
        return _closest(self.lanes, position, heading)


def _collect(network: Any) -> _Lanes:
    from highway_env.road.lane import CircularLane, StraightLane

    indexes, lanes, shapes = [], [], []
    for start, ends in network.graph.items():
        for end, parallel in ends.items():
            for k, lane in enumerate(parallel):
                indexes.append((start, end, k))
                lanes.append(lane)
                shapes.append(_shape(lane, StraightLane, CircularLane))
    return _Lanes(indexes, lanes, shapes)


def _shape(lane: Any, straight: Any, circular: Any) -> tuple[Any, ...]:
    # exact types: a subclass (SineLane is a StraightLane) measures differently
    if type(lane) is straight:
        (x0, y0), (ux, uy), (lx, ly) = lane.start, lane.direction, lane.direction_lateral
        return ("straight", *map(float, (x0, y0, ux, uy, lx, ly, lane.heading, lane.length)))
    if type(lane) is circular:
        cx, cy = lane.center
        values = (cx, cy, lane.radius, lane.start_phase, lane.direction, lane.length)
        return ("circular", *map(float, values))
    return ("other",)


def _wrap(x: float) -> float:
    return ((x + math.pi) % (2 * math.pi)) - math.pi  # highway-env's utils.wrap_to_pi


def _bound(shape: tuple[Any, ...], x: float, y: float, heading: float | None) -> float:
    """The lane's distance_with_heading to within rounding (-inf for a lane not measured here)."""
    if shape[0] == "straight":
        _, x0, y0, ux, uy, lx, ly, psi, length = shape
        dx, dy = x - x0, y - y0
        s, r = dx * ux + dy * uy, dx * lx + dy * ly
    elif shape[0] == "circular":
        _, cx, cy, radius, phase, sense, length = shape
        dx, dy = x - cx, y - cy
        phi = phase + _wrap(math.atan2(dy, dx) - phase)
        s = sense * (phi - phase) * radius
        r = sense * (radius - math.hypot(dx, dy))
        psi = sense * s / radius + phase + math.pi / 2 * sense
    else:
        return -math.inf
    angle = 0.0 if heading is None else abs(_wrap(heading - psi))
    return float(abs(r) + max(s - length, 0.0) + max(-s, 0.0) + angle)


def _closest(lanes: _Lanes, position: np.ndarray, heading: float | None) -> tuple[str, str, int]:
    x, y = float(position[0]), float(position[1])
    h = None if heading is None else float(heading)
    bounds = [_bound(shape, x, y, h) for shape in lanes.shapes]
    nearest = min((b for b in bounds if b != -math.inf), default=math.inf)
    # in the network's order, as highway-env's loop; where a distance is NaN (a position that is not
    # finite, a lane of no length), every lane: np.argmin's first NaN is then highway-env's answer
    candidates: Sequence[int] = [i for i, b in enumerate(bounds) if b <= nearest + MARGIN]
    if any(math.isnan(b) for b in bounds) or not candidates:
        candidates = range(len(bounds))
    exact = [lanes.lanes[i].distance_with_heading(position, heading) for i in candidates]
    return lanes.indexes[candidates[int(np.argmin(exact))]]
