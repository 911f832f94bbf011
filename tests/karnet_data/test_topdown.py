"""topdown.render_gray is highway-env's render in grey, byte for byte, on the roads karnet drives."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from karnet_data.sources.highway import topdown
from karnet_data.sources.highway.rollout import HighwayConfig, make_env


@pytest.mark.parametrize("env_id", ["racetrack-v0", "highway-v0"])
def test_the_fast_render_gives_highway_envs_pixels(env_id: str) -> None:
    env = make_env(HighwayConfig(env_id=env_id, other_vehicles=4))
    env.reset(seed=3)
    assert topdown.render_gray(env).shape == (512, 512)  # the first frame makes the viewer
    env.action_space.seed(0)
    drawn = []
    for _ in range(40):  # the car moves, so the window does: lanes enter and leave it
        env.step(env.action_space.sample())
        fast = topdown.render_gray(env)
        reference = cv2.cvtColor(np.asarray(env.render()), cv2.COLOR_RGB2GRAY)
        assert fast.dtype == np.uint8 and np.array_equal(fast, reference)
        drawn.append(fast)
    assert len({frame.tobytes() for frame in drawn}) > 1  # not one frame compared over and over
    env.close()


def test_lanes_outside_the_window_are_not_drawn(monkeypatch: pytest.MonkeyPatch) -> None:
    from highway_env.road.graphics import LaneGraphics

    env = make_env(HighwayConfig(env_id="racetrack-v0", other_vehicles=1))
    env.reset(seed=0)
    topdown.render_gray(env)
    drawn: list[object] = []
    monkeypatch.setattr(LaneGraphics, "display", classmethod(lambda cls, lane, surface: drawn.append(lane)))
    lanes = topdown._lane_points(env.unwrapped.road.network)
    env.unwrapped.vehicle.position = np.array([400.0, 400.0])  # far from the track: nothing to draw
    topdown.render_gray(env)
    assert len(lanes) == 18 and drawn == []
    env.unwrapped.vehicle.position = lanes[0][1][0]  # on the first lane: it is drawn, first
    topdown.render_gray(env)
    assert drawn[0] is lanes[0][0] and len(drawn) < len(lanes)
    env.close()
