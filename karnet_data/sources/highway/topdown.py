"""highway-env's top-down render, the same pixels in less time: lanes outside the window are not drawn.

`RoadGraphics.display` draws every lane of the road network in every frame: the racetrack's 18 lanes,
most of them outside the 93 m window, where pygame clips every stripe away after highway-env has
computed it. `get_image` then copies the surface pixel by pixel (pygame's `array3d`, then a transpose):
as long again as the drawing. Here the lanes whose every point lies `MARGIN_M` outside the window are
skipped, the rest drawn in highway-env's order by its own `LaneGraphics`, and the grey frame converted
straight from the surface's memory (BGRA on a little-endian machine: checked, else `env.render()`).
tests/karnet_data/test_topdown.py checks the frames against `env.render()`'s, byte for byte.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from karnet_data.records import ImageArray

SAMPLE_M = 2.0  # lane points this far apart along the lane: a stripe between two lies within 1 m of one
# a lane is drawn out to half its width (<= 2.5 m on highway-env's roads) beyond its centre line; the
# margin covers that, the 1 m between samples, and more
MARGIN_M = 10.0

_lanes: tuple[Any, list[tuple[Any, np.ndarray]]] | None = None  # (network, its lanes and their points)


BGRA_MASKS = (0xFF0000, 0xFF00, 0xFF, 0)  # R, G, B, A of a 32-bit surface whose bytes are B, G, R, A


def render_gray(env: Any) -> ImageArray:
    """`cv2.cvtColor(env.render(), cv2.COLOR_RGB2GRAY)`, (H, W) uint8, for an env made with render_mode
    rgb_array and offscreen rendering (`rollout.make_env`)."""
    base = env.unwrapped
    viewer = base.viewer
    if viewer is None or not viewer.offscreen or viewer.vehicle_trajectory or type(viewer).agent_display:
        return _gray(env)  # the first frame makes the viewer; the rest: a window, or what is not drawn here
    surface = viewer.sim_surface
    if surface.get_bitsize() != 32 or tuple(surface.get_masks()) != BGRA_MASKS or not np.little_endian:
        return _gray(env)
    from highway_env.envs.common.graphics import ObservationGraphics
    from highway_env.road.graphics import LaneGraphics, RoadGraphics

    surface.move_display_window_to(viewer.window_position())
    surface.fill(surface.GREY)
    size = np.array([surface.get_width(), surface.get_height()]) / surface.scaling
    low, high = surface.origin - MARGIN_M, surface.origin + size + MARGIN_M
    for lane, points in _lane_points(base.road.network):
        if ((points >= low) & (points <= high)).all(axis=1).any():
            LaneGraphics.display(lane, surface)
    RoadGraphics.display_road_objects(base.road, surface, offscreen=viewer.offscreen)
    frequency = base.config["simulation_frequency"]
    RoadGraphics.display_traffic(
        base.road, surface, simulation_frequency=frequency, offscreen=viewer.offscreen
    )
    ObservationGraphics.display(base.observation_type, surface)
    rows = np.frombuffer(surface.get_buffer(), np.uint8).reshape(surface.get_height(), -1, 4)
    return np.asarray(cv2.cvtColor(rows[:, : surface.get_width()], cv2.COLOR_BGRA2GRAY), np.uint8)


def _gray(env: Any) -> ImageArray:
    return np.asarray(cv2.cvtColor(np.asarray(env.render()), cv2.COLOR_RGB2GRAY), np.uint8)


def _lane_points(network: Any) -> list[tuple[Any, np.ndarray]]:
    """The network's drawn lanes in highway-env's order, each with its centre line every SAMPLE_M."""
    global _lanes
    if _lanes is None or _lanes[0] is not network:  # a new episode's road
        lanes = []
        for start, ends in network.graph.items():
            for end, parallel in ends.items():
                for i, lane in enumerate(parallel):
                    if (start, end, i) not in network.reversed_lane_indices:
                        lanes.append((lane, _points(lane)))
        _lanes = (network, lanes)
    return _lanes[1]


def _points(lane: Any) -> np.ndarray:
    longitudinal = np.append(np.arange(0.0, lane.length, SAMPLE_M), lane.length)
    return np.array([lane.position(s, 0.0) for s in longitudinal])
