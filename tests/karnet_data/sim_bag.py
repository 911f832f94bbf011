"""Udacity-shaped ROS1 bags of highway-env drives seen by the forward camera: "real" data whose geometry
the simulator shares, for the sim-to-real tests and benchmark (`karnet reproduce --data`).

One bag per drive, in the topic layout of `karnet_data/topic_maps/udacity.toml`: JPEG frames of the
forward camera on /center_camera/image_color/compressed at the drive's camera rate, the simulated IMU
(100 Hz) and GNSS fixes (1 Hz) as the highway source makes them, and the car's CAN reports at 50 Hz: the
executed road-wheel angle times the MKZ steering ratio with the speed (/vehicle/steering_report) and the
longitudinal acceleration (/vehicle/brake_info_report). Header stamps are the sensor times; a bag's
receive time is that plus a fixed latency.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from karnet_data.sources.highway.rollout import HighwayConfig, HighwayDrive, recipe_seeds
from tests.karnet_data.bag_factory import (
    STEERING_RATIO,
    Record,
    Written,
    _Messages,
    _write_bag,
    brake_info_message,
    jpeg,
    typestore,
)

LATENCY_NS = 5_000_000


def udacity_like(image_px: int = 96, camera_hz: int = 10, steps: int = 200, seed: int = 7) -> HighwayConfig:
    """The recipe of the "real" drives: the forward camera at a dashcam rate, another seed than a sim set."""
    return HighwayConfig(
        view="front", image_px=image_px, camera_hz=camera_hz, steps=steps, episodes=2, seed=seed
    )


def write_sim_drives(folder: Path, config: HighwayConfig) -> list[Path]:
    """One Udacity-shaped bag per episode of `config`, each in a folder of its own (one drive each, as
    the episodes share the simulator's clock), named by a start time as Udacity's are."""
    paths = []
    for index, seed in enumerate(recipe_seeds(config)):
        name = f"2016-11-{18 + index:02d}-10-00-00"
        (folder / name).mkdir(parents=True, exist_ok=True)
        paths.append(write_sim_drive(folder / name / f"{name}.bag", HighwayDrive(config, index, seed)))
    return paths


def write_sim_drive(path: Path, drive: HighwayDrive) -> Path:
    store = typestore()
    m = _Messages(store)
    signals, roll = drive.read_signals(), drive.rollout()
    records: list[Record] = []
    for t_ns, gray in zip(signals.camera_t_ns, roll.frames, strict=True):
        records.append(
            (int(t_ns) + LATENCY_NS, "/center_camera/image_color/compressed", _frame(m, int(t_ns), gray))
        )
    imu, gnss = signals.streams["imu"], signals.streams["gnss"]
    records += [
        (int(t) + LATENCY_NS, "/vehicle/imu/data_raw", _imu(m, int(t), v))
        for t, v in zip(imu.t_ns, imu.values, strict=True)
    ]
    records += [
        (int(t) + LATENCY_NS, "/vehicle/gps/fix", _fix(m, int(t), v))
        for t, v in zip(gnss.t_ns, gnss.values, strict=True)
    ]
    traj = roll.trajectory
    every = drive.config.sim_hz // drive.config.sensors.can_hz
    for k in range(0, len(traj.t_ns), every):
        t = int(traj.t_ns[k])
        records.append(
            (
                t + LATENCY_NS,
                "/vehicle/steering_report",
                _steering(m, t, traj.steering_rad[k], traj.speed_mps[k]),
            )
        )
        records.append(
            (
                t + LATENCY_NS,
                "/vehicle/brake_info_report",
                brake_info_message(m, t, float(traj.accel_mps2[k])),
            )
        )
    _write_bag(path, sorted(records), store, "lz4", Written(paths=[], camera_t_ns={}, frame_index={}))
    return path


def _frame(m: _Messages, t_ns: int, gray: np.ndarray) -> bytes:
    data = jpeg(cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR))
    msg = m.new(
        "sensor_msgs/msg/CompressedImage",
        header=m.header(t_ns, "center_camera"),
        format="jpeg",
        data=np.frombuffer(data, np.uint8),
    )
    return m.serialize(msg)


def _imu(m: _Messages, t_ns: int, values: np.ndarray) -> bytes:
    ax, ay, az, wx, wy, wz = (float(v) for v in values)
    msg = m.new(
        "sensor_msgs/msg/Imu",
        header=m.header(t_ns, "imu"),
        orientation=m.new("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=np.array([-1.0] + [0.0] * 8),  # REP-145: no orientation estimate
        angular_velocity=m.vector3(wx, wy, wz),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=m.vector3(ax, ay, az),
        linear_acceleration_covariance=np.zeros(9),
    )
    return m.serialize(msg)


def _fix(m: _Messages, t_ns: int, values: np.ndarray) -> bytes:
    lat, lon, alt = (float(v) for v in values)
    msg = m.new(
        "sensor_msgs/msg/NavSatFix",
        header=m.header(t_ns, "gps"),
        status=m.new("sensor_msgs/msg/NavSatStatus", status=0, service=1),
        latitude=lat,
        longitude=lon,
        altitude=alt,
        position_covariance=np.diag([1.0, 1.0, 4.0]).reshape(-1),
        position_covariance_type=2,  # diagonal known
    )
    return m.serialize(msg)


def _steering(m: _Messages, t_ns: int, road_wheel_rad: float, speed_mps: float) -> bytes:
    fields: dict[str, object] = {
        "header": m.header(t_ns),
        "steering_wheel_angle": float(STEERING_RATIO * road_wheel_rad),
        "speed": float(speed_mps),
        "driver": True,
    }
    names = [f[0] for f in m.store.fielddefs["dbw_mkz_msgs/msg/SteeringReport"][1]]
    defaults = dict.fromkeys(names, 0.0) | {
        n: False for n in names if n.startswith(("fault", "enabled", "override"))
    }
    return m.serialize(m.new("dbw_mkz_msgs/msg/SteeringReport", **(defaults | fields)))
