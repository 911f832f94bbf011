"""Oracle: the PID drives a kinematic bicycle onto a given line and holds the target speed."""

from __future__ import annotations

import math

from karnet_models.driving.pid import PidController


def test_the_pid_drives_a_kinematic_car_onto_the_line_y_equals_zero() -> None:
    dt, wheelbase, lookahead = 0.05, 2.5, 6.0
    x, y, yaw, v = 0.0, 2.0, 0.2, 5.0  # 2 m left of the line, heading away from it
    pid = PidController(dt)
    for _ in range(400):  # 20 s
        # the waypoint: the point on the line `lookahead` ahead, in the car's frame
        dx, dy = x + lookahead - x, -y
        wx = math.cos(yaw) * dx + math.sin(yaw) * dy
        wy = -math.sin(yaw) * dx + math.cos(yaw) * dy
        steering, accel = pid.step((wx, wy), 8.0, v)
        v += accel * dt
        x += v * math.cos(yaw) * dt
        y += v * math.sin(yaw) * dt
        yaw += v / wheelbase * math.tan(steering) * dt
    assert abs(y) < 0.05 and abs(yaw) < 0.02
    assert abs(v - 8.0) < 0.1


def test_the_steering_changes_at_most_a_tenth_of_full_scale_per_step() -> None:
    pid = PidController(0.05)
    steering, _ = pid.step((1.0, 5.0), 5.0, 5.0)  # a waypoint far to the left
    assert math.isclose(steering, 0.1 * math.pi / 3)
