"""The vehicle-frame state columns: oracle trajectories with known speed, accelerations and yaw rate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from karnet_data.format.dataset import open_dataset
from karnet_data.format.schema import EGO_COLUMNS
from karnet_data.records import FloatArray, Int64Array
from karnet_data.stages.ego import EgoTracker, ego_states, frame_period_s

DT_NS = 50_000_000  # 20 Hz
PERIOD_S = DT_NS / 1e9
G = 9.80665


def stamps(n: int) -> Int64Array:
    return 1_000_000_000 + np.arange(n, dtype=np.int64) * DT_NS


def ekf_rows(position: FloatArray, velocity: FloatArray) -> FloatArray:
    return np.column_stack([position, velocity])


def circle(n: int, speed: float, radius: float, left: bool = True) -> dict[str, FloatArray]:
    """Constant speed on a circle: the EKF rows at t_k (corrected) and at t_{k+1} (predicted), and the
    IMU a car on it reads (centripetal specific force to the left of a left turn, yaw rate v/R)."""
    omega = (1 if left else -1) * speed / radius
    t_s = np.arange(n + 1) * DT_NS / 1e9
    psi = 0.3 + omega * t_s
    v = speed * np.column_stack([np.cos(psi), np.sin(psi)])
    p = radius * np.column_stack([np.sin(psi), -np.cos(psi)]) * (1 if left else -1)
    rows = ekf_rows(p, v)
    imu = np.zeros((n, 6))
    imu[:, 1], imu[:, 2], imu[:, 5] = omega * speed, G, omega
    return {"corrected": rows[:-1], "predicted": rows[1:], "imu": imu}


@pytest.mark.parametrize("left", [True, False])
def test_a_circle_at_constant_speed_has_yaw_rate_v_over_r_and_lateral_acceleration_v2_over_r(
    left: bool,
) -> None:
    speed, radius, n = 15.0, 60.0, 40
    c = circle(n, speed, radius, left)
    sign = 1 if left else -1
    for gyro_usable in (True, False):
        ego_c, ego_p = ego_states(
            stamps(n), c["corrected"], c["predicted"], c["imu"], gyro_usable=gyro_usable, period_s=PERIOD_S
        )
        np.testing.assert_allclose(ego_c[:, 0], speed)
        np.testing.assert_allclose(ego_c[:, 2], sign * speed**2 / radius)
        np.testing.assert_allclose(ego_c[:, 3], sign * speed / radius, rtol=1e-9)
        np.testing.assert_allclose(ego_p[:, 0], speed)
        np.testing.assert_allclose(ego_p[:, 1], 0.0, atol=1e-9)  # along the step's mean heading: exact
        np.testing.assert_allclose(ego_p[:, 2], sign * speed**2 / radius, rtol=1e-4)
        np.testing.assert_allclose(ego_p[:, 3], sign * speed / radius, rtol=1e-9)


def test_a_straight_line_at_constant_acceleration_from_standstill() -> None:
    n, accel, heading = 30, 2.0, -2.5  # heading in the third quadrant: no special angle
    t_s = np.arange(n + 1) * DT_NS / 1e9
    direction = np.array([np.cos(heading), np.sin(heading)])
    rows = ekf_rows(0.5 * accel * t_s[:, None] ** 2 * direction, accel * t_s[:, None] * direction)
    imu = np.tile([accel, 0.0, G, 0.0, 0.0, 0.0], (n, 1))
    attitude = np.full(n, heading)  # what the filter's orientation says before the velocity defines one
    ego_c, ego_p = ego_states(
        stamps(n), rows[:-1], rows[1:], imu, gyro_usable=False, period_s=PERIOD_S, attitude_yaw_rad=attitude
    )
    np.testing.assert_allclose(ego_c[:, 0], accel * t_s[:-1])
    np.testing.assert_allclose(ego_c[:, 1:3], [[accel, 0.0]] * n)
    np.testing.assert_allclose(ego_p[:, 0], accel * t_s[1:])
    # the first frames are below 0.5 m/s: the filter's attitude stands in for the heading, never NaN
    np.testing.assert_allclose(ego_p[:, 1:], [[accel, 0.0, 0.0]] * n, atol=1e-9)
    np.testing.assert_allclose(ego_c[:, 3], 0.0, atol=1e-9)


def test_the_first_frame_after_initialisation_takes_the_predicted_steps_yaw_rate() -> None:
    c = circle(12, 10.0, 50.0)
    corrected, predicted = c["corrected"].copy(), c["predicted"].copy()
    corrected[:4] = predicted[:4] = np.nan  # the EKF had not initialised yet
    ego_c, ego_p = ego_states(
        stamps(12), corrected, predicted, c["imu"], gyro_usable=False, period_s=PERIOD_S
    )
    assert np.isnan(ego_c[:4, 0]).all() and np.isnan(ego_p[:4]).all()
    assert ego_c[4, 3] == pytest.approx(10.0 / 50.0, rel=1e-9)  # not a silent 0
    np.testing.assert_allclose(ego_c[4:, 3], 10.0 / 50.0, rtol=1e-9)


def test_the_heading_is_held_while_the_car_stands() -> None:
    tracker = EgoTracker(gyro_usable=False, period_s=PERIOD_S)
    moving = np.array([0.0, 0.0, 3.0, 3.0])  # heading pi/4
    tracker.step(0, moving, moving, np.zeros(6), attitude_yaw_rad=1.0)
    stopped, rolling_back = np.array([0.0, 0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, -0.1])
    _, ego_p = tracker.step(DT_NS, stopped, rolling_back, np.zeros(6), attitude_yaw_rad=1.0)
    # the step's velocity change is resolved along the held heading (pi/4), not the attitude (1 rad)
    dv = np.array([0.0, -0.1]) / PERIOD_S
    along = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4)])
    assert ego_p[1] == pytest.approx(float(dv @ along))
    assert ego_p[3] == 0.0  # no heading change below the speed limit


def test_the_predicted_step_spans_the_camera_period_the_median_frame_interval() -> None:
    t = np.array([0, 50, 100, 200], dtype=np.int64) * 1_000_000
    assert frame_period_s(t) == pytest.approx(0.05)
    assert frame_period_s(t[:1]) == 0.0


def test_the_ego_state_of_a_frame_uses_nothing_after_it() -> None:
    c = circle(20, 10.0, 50.0)
    full = ego_states(
        stamps(20), c["corrected"], c["predicted"], c["imu"], gyro_usable=False, period_s=PERIOD_S
    )
    cut = ego_states(
        stamps(12),
        c["corrected"][:12],
        c["predicted"][:12],
        c["imu"][:12],
        gyro_usable=False,
        period_s=PERIOD_S,
    )
    np.testing.assert_array_equal(full[0][:12], cut[0])
    np.testing.assert_array_equal(full[1][:12], cut[1])


def test_a_one_frame_drive_has_no_step_and_no_nan() -> None:
    row = np.array([[0.0, 0.0, 3.0, 4.0]])
    ego_c, ego_p = ego_states(stamps(1), row, row, np.zeros((1, 6)), gyro_usable=False, period_s=0.0)
    assert ego_c.tolist() == [[5.0, 0.0, 0.0, 0.0]] and ego_p.tolist() == [[5.0, 0.0, 0.0, 0.0]]


def test_ingest_writes_the_ego_columns_and_their_train_statistics(tiny_highway: Path) -> None:
    ds = open_dataset(tiny_highway)
    table = pq.read_table(ds.shard_paths()[0])
    corrected = np.asarray(table["ekf_corrected"].to_pylist())
    ego_c = np.asarray(table["ego_corrected"].to_pylist())
    ego_p = np.asarray(table["ego_predicted"].to_pylist())
    assert ego_c.shape == ego_p.shape == (table.num_rows, 4) and np.isfinite(ego_c).all()
    np.testing.assert_allclose(ego_c[:, 0], np.hypot(corrected[:, 2], corrected[:, 3]))
    np.testing.assert_array_equal(ego_c[:, 1], table["imu_ax_mps2"].to_numpy())
    np.testing.assert_array_equal(ego_c[:, 3], table["imu_wz_radps"].to_numpy())  # highway's gyro works
    for column in EGO_COLUMNS:
        for i in range(4):
            assert ds.column_stats(f"{column}[{i}]").count == ds.info.splits["train"].frames
