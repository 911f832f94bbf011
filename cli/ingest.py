"""`karnet ingest udacity | rosbag`: datasets from real ROS bags (ROS1 .bag, ROS2 folders, .mcap)."""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Any

import typer

from .common import fails_cleanly
from .ingest import MCAP, OUT, OVERWRITE, WORKERS, run_build

PATHS = typer.Argument(..., help="ROS1 .bag files, ROS2 bag folders, .mcap files, or folders of them.")
ATTITUDE = typer.Option(
    "gyro",
    "--attitude",
    help="EKF attitude: gyro (integrate the angular rate) or imu-orientation (the IMU message's "
    "quaternion, for IMUs whose gyro reads zero, like the Udacity CH03 drives').",
)
SEED = typer.Option(0, "--seed", help="Seed of the train/val/test assignment of drives.")
JOIN_GAP = typer.Option(5.0, "--join-gap-s", min=0.0, help="Pause (s) that separates two drives in a folder.")


class Camera(enum.StrEnum):
    CENTER = "center"
    LEFT = "left"
    RIGHT = "right"


CAMERA = typer.Option(
    Camera.CENTER, "--camera", help="Which camera; left/center are swapped back in 2016-10-25* bags."
)
TOPIC_MAP = typer.Option(
    ..., "--topics", help="Topic map (TOML); `karnet inspect BAGS --topic-map` prints a starter."
)
CAMERA_CHOICE = typer.Option(None, "--camera", help="A camera choice of the topic map, if it has any.")


@fails_cleanly
def udacity(
    paths: list[Path] = PATHS,
    out: Path = OUT,
    camera: Camera = CAMERA,
    join_gap_s: float = JOIN_GAP,
    workers: int = WORKERS,
    overwrite: bool = OVERWRITE,
    seed: int = SEED,
    mcap: bool = MCAP,
    attitude: str = ATTITUDE,
) -> None:
    """Build a dataset from Udacity self-driving-car bags with the shipped topic map.

    Steering is the road-wheel angle (steering_wheel_angle / 14.8); acceleration is
    brake_info_report.accel_over_ground where present, else the smoothed derivative of the speed;
    GNSS /fix is preferred over /vehicle/gps/fix. Check bags first with `karnet inspect`.

    Bags of one folder form one drive (one episode) while each starts no later than --join-gap-s
    after the previous ones end: recordings split by size or sensor group are merged by time. A
    longer pause, or another folder, starts a new drive. Folders are searched recursively.
    """
    from karnet_data.sources.rosbag.udacity import UdacitySource

    source = UdacitySource(paths, camera=camera.value, join_gap_s=join_gap_s)
    # The CH03_002 sample's quaternion turns ENU into the body (measured: benchmarks/RESULTS.md).
    ekf = _ekf(attitude, orientation_frame="enu_to_body")
    _build(source, out, workers=workers, overwrite=overwrite, seed=seed, mcap=mcap, ekf=ekf)


@fails_cleanly
def rosbag(
    paths: list[Path] = PATHS,
    topics: Path = TOPIC_MAP,
    out: Path = OUT,
    camera: str | None = CAMERA_CHOICE,
    join_gap_s: float = JOIN_GAP,
    workers: int = WORKERS,
    overwrite: bool = OVERWRITE,
    seed: int = SEED,
    mcap: bool = MCAP,
    attitude: str = ATTITUDE,
) -> None:
    """Build a dataset from any ROS bags that rosbags reads, through a topic map.

    The map names, per stream (camera, imu, gnss, steering, accel, speed), the topics in preference
    order and the message field paths; karnet_data/topic_maps/udacity.toml is a complete example.

    Bags of one folder form one drive (one episode) while each starts no later than --join-gap-s
    after the previous ones end: recordings split by size or sensor group are merged by time. A
    longer pause, or another folder, starts a new drive. Folders are searched recursively.
    """
    from karnet_data.sources.rosbag.source import RosbagSource, load_topic_map

    topic_map = load_topic_map(topics)
    if camera is not None:
        topic_map = topic_map.with_camera(camera)
    source = RosbagSource(paths, topic_map, join_gap_s=join_gap_s)
    ekf = _ekf(attitude, orientation_frame="body_to_enu")  # the ROS convention
    _build(source, out, workers=workers, overwrite=overwrite, seed=seed, mcap=mcap, ekf=ekf)


def _ekf(attitude: str, *, orientation_frame: str) -> Any:
    from karnet_data.stages.ekf import EkfConfig

    if attitude not in ("gyro", "imu-orientation"):
        raise typer.BadParameter("--attitude must be gyro or imu-orientation")
    if attitude == "gyro":
        return EkfConfig()
    return EkfConfig(attitude="imu_orientation", orientation_frame=orientation_frame)  # type: ignore[arg-type]


def _build(source: Any, out: Path, *, workers: int, overwrite: bool, seed: int, mcap: bool, ekf: Any) -> None:
    import dataclasses

    from karnet_data.build.pipeline import IngestConfig
    from karnet_data.stages.splits import SplitConfig

    config = IngestConfig(split=dataclasses.replace(SplitConfig(), seed=seed), ekf=ekf)
    run_build(source, config, out, workers=workers, overwrite=overwrite, expected_frames=None, mcap=mcap)
