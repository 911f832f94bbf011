"""The forward camera on highway-env roads: pinhole geometry, sign conventions, clipping, determinism."""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from karnet_data.errors import ConfigError
from karnet_data.sources.highway.front_camera import (
    SUBPIXEL_BITS,
    FrontCameraConfig,
    _Camera,
    _positions,
    _vertices,
    render_front,
)

CAMERA = FrontCameraConfig(pitch_deg=3.0)
LANE_WIDTH_M = 4.0  # highway-env's default: straight_road_network's lanes are at y = 0, 4, 8
EGO_XY = (100.0, 4.0)  # the middle of three lanes, heading +x: lane y = 0 is on its left (y points down)


def focal_px(config: FrontCameraConfig) -> float:
    return config.image_px / 2 / math.tan(math.radians(config.hfov_deg) / 2)


def horizon_row(config: FrontCameraConfig) -> float:
    """The pinhole's horizon, written out independently of the module: c - f tan(pitch)."""
    return (config.image_px - 1) / 2 - focal_px(config) * math.tan(math.radians(config.pitch_deg))


def straight_road(heading_rad: float = 0.0, lanes: int = 3) -> Any:
    """A three-lane straight road through the origin along heading_rad, 1 km long, and no vehicles."""
    from highway_env.road.lane import LineType, StraightLane
    from highway_env.road.road import Road, RoadNetwork

    forward = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    right = np.array([-forward[1], forward[0]])
    network = RoadNetwork()
    for lane in range(lanes):
        offset = lane * LANE_WIDTH_M * right
        line_types = (
            LineType.CONTINUOUS_LINE if lane == 0 else LineType.STRIPED,
            LineType.CONTINUOUS_LINE if lane == lanes - 1 else LineType.NONE,
        )
        network.add_lane("0", "1", StraightLane(offset, offset + 1000 * forward, line_types=line_types))
    return Road(network=network)


def add_car(road: Any, forward_m: float, right_m: float, heading_rad: float = 0.0) -> Any:
    """A vehicle at forward_m, right_m from the ego's place, in the frame of a road along heading_rad."""
    from highway_env.vehicle.kinematics import Vehicle

    forward = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    right = np.array([-forward[1], forward[0]])
    place = EGO_XY[0] * forward + EGO_XY[1] * right + forward_m * forward + right_m * right
    car = Vehicle(road, place, heading=heading_rad)
    road.vehicles.append(car)
    return car


def scene(*cars: tuple[float, float], config: FrontCameraConfig = CAMERA) -> np.ndarray:
    """The ego's frame on the straight road with cars at (forward_m, right_m) from it."""
    road = straight_road()
    ego = add_car(road, 0.0, 0.0)
    for forward_m, right_m in cars:
        add_car(road, forward_m, right_m)
    return render_front(road, ego, config)


def car_pixels(image: np.ndarray, config: FrontCameraConfig = CAMERA) -> np.ndarray:
    """(row, column) of the pixels darker than any road, verge or sky: the boxes."""
    return np.argwhere(image < min(config.ground_shade, config.road_shade) - 10)


def test_the_frame_is_square_grayscale_sky_above_the_horizon_and_ground_below() -> None:
    image = scene()
    assert image.shape == (CAMERA.image_px, CAMERA.image_px) and image.dtype == np.uint8
    first_ground = math.ceil(horizon_row(CAMERA))
    assert (image[:first_ground] == CAMERA.sky_shade).all()
    assert (image[first_ground:] != CAMERA.sky_shade).any(axis=1).all()
    assert image[first_ground, 0] == CAMERA.ground_shade  # the verge beside the road, far off


@pytest.mark.parametrize("pitch_deg", [0.0, 2.0, 5.0, -3.0])
def test_the_horizon_row_follows_the_pitch(pitch_deg: float) -> None:
    config = FrontCameraConfig(pitch_deg=pitch_deg)
    image = scene(config=config)
    sky_rows = int((image[:, 0] == config.sky_shade).sum())  # the first ground row is ceil(v_h)
    assert sky_rows == math.ceil(horizon_row(config))
    assert config.horizon_row == pytest.approx(horizon_row(config))
    if pitch_deg > 0:  # looking down puts the horizon above the centre
        assert sky_rows < config.image_px / 2


def test_the_road_edges_are_the_lines_that_meet_at_the_vanishing_point() -> None:
    """A ground line at lateral offset b projects to u = c + (b cos θ / h)(v - v_h): a straight line
    through the vanishing point (c, v_h) whose spread grows with b. The edge lines are at b = ±6 m."""
    image = scene()
    c, v_h = (CAMERA.image_px - 1) / 2, horizon_row(CAMERA)
    rows = np.arange(math.ceil(v_h) + 6, math.ceil(v_h) + 30)  # where both edges are in the frame
    left, right = [], []
    for row in image[rows] > (CAMERA.road_shade + CAMERA.marking_shade) / 2:
        # The outermost runs of marking pixels; a run is centred on its line.
        bounds = np.flatnonzero(np.diff(np.concatenate([[0], row.astype(np.int8), [0]])))
        left.append((bounds[0] + bounds[1] - 1) / 2)
        right.append((bounds[-2] + bounds[-1] - 1) / 2)
    (left_slope, left_at_0), (right_slope, right_at_0) = np.polyfit(rows, left, 1), np.polyfit(rows, right, 1)
    meet_row = (right_at_0 - left_at_0) / (left_slope - right_slope)
    meet_column = left_at_0 + left_slope * meet_row
    # OpenCV scan-converts an edge at the top of each row: half a row low, at worst (lines the same).
    assert meet_row == pytest.approx(v_h, abs=1.0) and meet_column == pytest.approx(c, abs=0.5)
    spread = 1.5 * LANE_WIDTH_M * math.cos(math.radians(CAMERA.pitch_deg)) / CAMERA.height_m
    assert -left_slope == pytest.approx(spread, rel=0.02) and right_slope == pytest.approx(spread, rel=0.02)


def test_a_car_ahead_in_the_lane_is_centred_below_the_horizon_and_grows_as_it_comes_closer() -> None:
    far_image, near_image = scene((40.0, 0.0)), scene((20.0, 0.0))
    far, near = car_pixels(far_image), car_pixels(near_image)
    c, v_h = (CAMERA.image_px - 1) / 2, horizon_row(CAMERA)
    for pixels in (far, near):
        assert len(pixels) and abs(pixels[:, 1].mean() - c) < 0.5
        assert pixels[:, 0].min() >= v_h - 1  # its roof, at the camera's height, is on the horizon
        assert pixels[:, 0].max() > v_h + 5
    assert len(near) > 3 * len(far)
    # Its rear is 2 m wide; its roof, at the camera's height, is at Z = a cos θ: f W / Z pixels across.
    rear_m = 20.0 - 2.5 - CAMERA.forward_m
    z = rear_m * math.cos(math.radians(CAMERA.pitch_deg))
    middle_row = near_image[int(np.median(near[:, 0]))]
    width = int((middle_row <= middle_row.min() + 5).sum())  # the fully covered pixels
    assert width == pytest.approx(focal_px(CAMERA) * 2.0 / z, abs=1.5)


def test_a_car_in_the_lane_to_the_left_is_drawn_left_of_centre_and_one_to_the_right_right() -> None:
    c = (CAMERA.image_px - 1) / 2
    left = car_pixels(scene((30.0, -LANE_WIDTH_M)))  # lane y = 0: north of an eastbound ego, its left
    right = car_pixels(scene((30.0, LANE_WIDTH_M)))
    assert left[:, 1].max() < c < right[:, 1].min()


def test_a_car_behind_the_camera_is_not_drawn() -> None:
    assert scene((-15.0, 0.0)).tobytes() == scene().tobytes()
    assert scene((-15.0, -LANE_WIDTH_M)).tobytes() == scene().tobytes()


def test_a_car_alongside_is_clipped_at_the_near_plane_not_folded_over() -> None:
    """Its rear is behind the camera: projected without clipping it would land on the wrong side."""
    wide = FrontCameraConfig(pitch_deg=3.0, hfov_deg=120.0)  # its side, 3 m to the left, in view
    pixels = car_pixels(scene((2.5, -LANE_WIDTH_M), config=wide), wide)
    assert len(pixels) and pixels[:, 1].min() == 0 and pixels[:, 1].max() < wide.image_px / 2


def test_ground_reaching_far_past_the_frames_sides_is_cut_to_the_frustum_before_it_overflows() -> None:
    """A vertex 1 mm past a 1 cm near plane, 10 km to a side, would sit at 1e9 px: past int32 at 1/16 px."""
    import cv2

    config = FrontCameraConfig(near_m=0.01, pitch_deg=0.0)
    camera = _Camera(SimpleNamespace(heading=0.0, position=np.zeros(2)), config)
    ground = config.height_m
    quad = np.array([(-1e4, ground, 0.011), (1e4, ground, 0.011), (1e4, ground, 50.0), (-1e4, ground, 50.0)])
    vertices = _vertices(quad, camera)
    assert vertices is not None and np.abs(vertices).max() < 2**31 / 64
    image = np.zeros((config.image_px, config.image_px), np.uint8)
    cv2.fillPoly(image, [vertices], 255, cv2.LINE_8, SUBPIXEL_BITS)
    far_row = (config.image_px - 1) / 2 + config.focal_px * ground / 50.0  # v = c + f Y / Z
    assert (image[math.ceil(far_row) + 1 :] == 255).all() and not image[: math.floor(far_row)].any()


def test_cars_are_drawn_far_to_near_so_the_nearer_one_hides_the_farther() -> None:
    tall = FrontCameraConfig(pitch_deg=3.0, vehicle_height_m=2.0)  # roofs above the camera: nested outlines
    both = scene((15.0, 0.0), (30.0, 0.0), config=tall)
    assert both.tobytes() == scene((15.0, 0.0), config=tall).tobytes()
    assert both.tobytes() != scene((30.0, 0.0), config=tall).tobytes()


def test_the_frame_depends_on_the_relative_geometry_only() -> None:
    """The same scene turned by 90 degrees (the road along +y, down in highway-env) looks the same."""
    road = straight_road(math.pi / 2)
    ego = add_car(road, 0.0, 0.0, math.pi / 2)
    add_car(road, 25.0, -LANE_WIDTH_M, math.pi / 2)
    turned = render_front(road, ego, CAMERA).astype(np.int16)
    plain = scene((25.0, -LANE_WIDTH_M)).astype(np.int16)
    assert (np.abs(turned - plain) > 8).mean() < 1e-3  # sub-pixel vertex rounding only


def test_rendering_is_deterministic() -> None:
    road = straight_road()
    ego = add_car(road, 0.0, 0.0)
    add_car(road, 25.0, 0.0)
    first = render_front(road, ego, CAMERA)
    assert render_front(road, ego, CAMERA).tobytes() == first.tobytes()  # cached lane geometry
    assert scene((25.0, 0.0)).tobytes() == first.tobytes()  # a fresh road, built anew


def test_lane_positions_are_highway_envs_own() -> None:
    from highway_env.road.lane import CircularLane, SineLane, StraightLane

    lanes = [
        StraightLane([3.0, -2.0], [40.0, 25.0]),
        CircularLane([10.0, 5.0], 20.0, 0.3, 2.0, clockwise=True),
        CircularLane([10.0, 5.0], 20.0, 2.0, 0.3, clockwise=False),
        SineLane([0.0, 0.0], [50.0, 0.0], 2.0, 0.2, 0.5),
    ]
    s, lateral = np.linspace(0.0, 30.0, 7), np.linspace(-2.5, 2.5, 7)
    for lane in lanes:
        expected = np.array([lane.position(a, b) for a, b in zip(s, lateral, strict=True)])
        np.testing.assert_allclose(_positions(lane, s, lateral), expected, atol=1e-9)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"image_px": 8}, r"image_px must be an integer in 16\.\.4096, got 8"),
        ({"image_px": 256.0}, r"image_px must be an integer"),
        ({"height_m": 0.0}, r"height_m must be a number in 0\.2\.\.10\.0, got 0\.0"),
        ({"pitch_deg": 30.0}, r"pitch_deg must be a number in -20\.0\.\.20\.0"),
        ({"hfov_deg": 180.0}, r"hfov_deg must be a number in 10\.0\.\.150\.0"),
        ({"hfov_deg": 20.0, "pitch_deg": 15.0}, r"pitch_deg must be within ±hfov_deg/2 = ±10\.0"),
        ({"max_distance_m": float("nan")}, r"max_distance_m must be a number"),
        ({"near_m": 10.0, "max_distance_m": 10.0}, r"near_m must be below max_distance_m \(10\.0\)"),
        ({"road_shade": 300}, r"road_shade must be an integer in 0\.\.255, got 300"),
    ],
)
def test_the_config_refuses_values_out_of_range(changes: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        FrontCameraConfig(**changes)


def test_a_racetrack_frame_shows_sky_above_the_road_ahead() -> None:
    from karnet_data.sources.highway.rollout import HighwayConfig, make_env

    env = make_env(HighwayConfig(env_id="racetrack-v0"))
    try:
        env.reset(seed=0)
        sim = env.unwrapped
        image = render_front(sim.road, sim.vehicle, CAMERA)
    finally:
        env.close()
    first_ground = math.ceil(horizon_row(CAMERA))
    assert image.std() > 10  # not a constant frame
    assert (image[: first_ground - 1] == CAMERA.sky_shade).all()  # a roof's antialiased rim may reach
    assert (image[first_ground:] != CAMERA.sky_shade).any(axis=1).all()
    bottom = image[-CAMERA.image_px // 4 :]
    assert (bottom == CAMERA.road_shade).mean() > 0.5  # the ego is on the road: asphalt below it
