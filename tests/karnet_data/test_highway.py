"""The highway-env source: autopilot rollouts, coordinates, virtual sensors, determinism."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from karnet_data.errors import ConfigError
from karnet_data.sources.highway import rollout as highway
from karnet_data.sources.highway.rollout import HighwayConfig, HighwayDrive, HighwaySource
from karnet_data.sources.highway.sensors import GRAVITY_MPS2

SHORT = HighwayConfig(episodes=2, steps=40)


@pytest.fixture(scope="module")
def drive() -> HighwayDrive:
    return HighwaySource(SHORT).drives()[0]


@pytest.mark.parametrize(("given", "chosen"), [(None, "offscreen"), ("dummy", "offscreen"), ("x11", "x11")])
def test_the_project_chooses_a_rendering_video_driver(given: str | None, chosen: str) -> None:
    """SDL's `dummy` driver renders black frames; importing the source swaps it (or none) for `offscreen`."""
    env = {k: v for k, v in os.environ.items() if k != "SDL_VIDEODRIVER"}
    if given is not None:
        env["SDL_VIDEODRIVER"] = given
    code = "import os, karnet_data.sources.highway.rollout; print(os.environ['SDL_VIDEODRIVER'])"
    shown = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert shown.stdout.strip() == chosen


def test_frames_are_heading_up_grayscale_with_a_distinct_ego(drive: HighwayDrive) -> None:
    frames = list(drive.iter_frames())
    assert len(frames) == 40
    image = frames[0].image
    assert image is not None and image.shape == (256, 256) and image.dtype == np.uint8
    # The ego is drawn black at the bottom centre: x 128, about 7/8 down the frame.
    assert image[220:228, 120:136].min() < 30
    assert np.median(image) == 100  # the road's grey


def test_stamps_are_int64_and_camera_runs_at_20_hz(drive: HighwayDrive) -> None:
    signals = drive.read_signals()
    dt_ms = np.diff(signals.camera_t_ns) / 1e6
    assert signals.camera_t_ns.dtype == np.int64
    assert abs(np.median(dt_ms) - 50.0) < 0.5 and (dt_ms > 0).all()
    assert np.median(np.diff(signals.streams["imu"].t_ns)) == 10_000_000  # 100 Hz
    assert np.median(np.diff(signals.streams["gnss"].t_ns)) == 1_000_000_000  # 1 Hz


def test_truth_velocity_is_the_derivative_of_truth_position(drive: HighwayDrive) -> None:
    traj = drive.rollout().trajectory
    dt = 0.01
    v_from_position = np.column_stack([np.diff(traj.east_m), np.diff(traj.north_m)]) / dt
    np.testing.assert_allclose(v_from_position, traj.velocity_mps[:-1], atol=1e-9)
    yaw_from_heading = np.diff(traj.yaw_rad) / dt
    np.testing.assert_allclose(yaw_from_heading, traj.yaw_rate_radps[:-1], atol=1e-9)


def test_imu_measures_gravity_and_the_turn(drive: HighwayDrive) -> None:
    imu = drive.read_signals().streams["imu"]
    assert imu.column("az_mps2").mean() == pytest.approx(GRAVITY_MPS2, abs=0.01)
    traj = drive.rollout().trajectory
    # the sample of step [k, k+1] is stamped at its end, k+1: steps 1 .. K-2 measured, stamps 2 .. K-1
    np.testing.assert_array_equal(imu.t_ns, traj.t_ns[2:])
    np.testing.assert_allclose(imu.column("wz_radps"), traj.yaw_rate_radps[1:-1], atol=0.01)


def test_left_turns_have_positive_steering_and_positive_yaw_rate() -> None:
    traj = HighwaySource(HighwayConfig(episodes=1, steps=60)).drives()[0].rollout().trajectory
    turning = np.abs(traj.steering_rad) > 0.05
    assert turning.any()
    assert (np.sign(traj.steering_rad[turning]) == np.sign(traj.yaw_rate_radps[turning])).all()


def test_rollouts_are_reproducible_and_seeds_differ() -> None:
    a = HighwaySource(SHORT).drives()[1].rollout()
    b = HighwaySource(SHORT).drives()[1].rollout()
    c = HighwaySource(HighwayConfig(episodes=2, steps=40, seed=1)).drives()[1].rollout()
    np.testing.assert_array_equal(a.trajectory.east_m, b.trajectory.east_m)
    assert all(np.array_equal(x, y) for x, y in zip(a.frames, b.frames, strict=True))
    assert not np.array_equal(a.trajectory.east_m[:100], c.trajectory.east_m[:100])


def test_intersection_env_does_not_leak_its_idm_parameters() -> None:
    from highway_env.vehicle.behavior import IDMVehicle

    before = {k: v for k, v in vars(IDMVehicle).items() if k.isupper()}
    HighwaySource(HighwayConfig(env_id="intersection-v0", episodes=1, steps=2, warmup_s=0.1)).drives()[
        0
    ].rollout()
    assert {k: v for k, v in vars(IDMVehicle).items() if k.isupper()} == before


def test_drives_pickle_without_frames(drive: HighwayDrive) -> None:
    import pickle

    restored = pickle.loads(pickle.dumps(drive))
    assert restored._rollout is None and restored.drive_id == "racetrack-s0-e0000"


def test_unknown_env_and_bad_rates_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="no environment 'nope-v0'"):
        highway.simulate(HighwayConfig(env_id="nope-v0", episodes=1, steps=1), 0)
    with pytest.raises(ConfigError, match="multiple of camera_hz"):
        HighwayConfig(camera_hz=30)
