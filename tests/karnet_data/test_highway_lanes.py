"""The lane-change stream of highway-env rollouts: the side of the ego's target lane, in ENU terms."""

from __future__ import annotations

import numpy as np

from karnet_data.sources.highway import rollout as highway
from karnet_data.sources.highway.lanes import lane_change_side
from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource
from karnet_data.stages.targets import LANE_CHANGE_COLUMNS, LANE_CHANGE_STREAM


def test_a_target_lane_to_the_north_of_an_eastbound_car_is_its_left() -> None:
    from highway_env.vehicle.behavior import IDMVehicle

    with highway.restored_vehicle_classes():
        env = highway.make_env(HighwayConfig(env_id="highway-v0")).unwrapped
        try:
            env.reset(seed=0)
            lane = ("0", "1", 1)  # highway-v0: lane i at sim y = 4 i (y down): lane 0 is north of lane 1
            car = IDMVehicle(env.road, env.road.network.get_lane(lane).position(50.0, 0.0), heading=0.0)
            car.lane_index = car.target_lane_index = lane
            assert lane_change_side(env.road, car) == 0
            car.target_lane_index = ("0", "1", 0)
            assert lane_change_side(env.road, car) == 1
            car.target_lane_index = ("0", "1", 2)
            assert lane_change_side(env.road, car) == -1
        finally:
            env.close()


def test_rollouts_record_the_side_of_each_step_as_a_stream() -> None:
    drive = HighwaySource(HighwayConfig(episodes=1, steps=20, warmup_s=0.0)).drives()[0]
    signals = drive.read_signals()
    stream = signals.streams[LANE_CHANGE_STREAM]
    assert stream.columns == LANE_CHANGE_COLUMNS
    np.testing.assert_array_equal(stream.t_ns, drive.rollout().trajectory.t_ns)  # one per simulation step
    assert set(np.unique(stream.values)) <= {-1.0, 0.0, 1.0}


def test_the_autopilots_first_lane_change_is_to_its_left_and_it_moves_left() -> None:
    # racetrack-v0 at highway-env's own start (env seed 0)
    roll = highway.simulate(HighwayConfig(steps=20, warmup_s=0.0, start="env"), 0)
    changing = np.flatnonzero(roll.lane_change)
    assert (changing[0], changing[-1]) == (9, 48) and (roll.lane_change[changing] == 1).all()
    traj = roll.trajectory
    assert abs(traj.yaw_rad[0]) < 0.05  # heading east: left is north
    assert traj.north_m[changing[-1]] - traj.north_m[0] > 2.0  # half a lane by when it crosses over
