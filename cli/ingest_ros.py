"""`karnet ingest udacity | rosbag`: datasets from real ROS bags (ROS1 .bag, ROS2 folders, .mcap)."""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Any

import typer

from .common import fails_cleanly

PATHS = typer.Argument(..., help="ROS1 .bag files, ROS2 bag folders, .mcap files, or folders of them.")
OUT = typer.Option(
    ..., "--out", "-o", help="Dataset folder to create (refused if it exists, see --overwrite)."
)
WORKERS = typer.Option(1, "--workers", "-j", min=1, help="Drives processed in parallel; output is identical.")
OVERWRITE = typer.Option(
    False, "--overwrite", help="Replace an existing dataset at --out (only once the new one is complete)."
)
MCAP = typer.Option(
    False, "--mcap", help="Also write mcap/EPISODE.mcap for Foxglove (not part of the version id)."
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
) -> None:
    """Build a dataset from Udacity self-driving-car bags with the shipped topic map.

    Steering is the road-wheel angle (steering_wheel_angle / 14.8); acceleration is
    brake_info_report.accel_over_ground where present, else the smoothed derivative of the speed;
    GNSS /fix is preferred over /vehicle/gps/fix. Check bags first with `karnet inspect`.

    Bags of one folder form one drive (one episode) while each starts no later than --join-gap-s
    after the previous ones end: recordings split by size or sensor group are merged by time. A
    longer pause, or another folder, starts a new drive. Folders are searched recursively.
    """
    from karnet_data.sources.udacity import UdacitySource

    source = UdacitySource(paths, camera=camera.value, join_gap_s=join_gap_s)
    _build(source, out, workers=workers, overwrite=overwrite, seed=seed, mcap=mcap)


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
) -> None:
    """Build a dataset from any ROS bags that rosbags reads, through a topic map.

    The map names, per stream (camera, imu, gnss, steering, accel, speed), the topics in preference
    order and the message field paths; karnet_data/topic_maps/udacity.toml is a complete example.

    Bags of one folder form one drive (one episode) while each starts no later than --join-gap-s
    after the previous ones end: recordings split by size or sensor group are merged by time. A
    longer pause, or another folder, starts a new drive. Folders are searched recursively.
    """
    from karnet_data.sources.rosbag import RosbagSource, load_topic_map

    topic_map = load_topic_map(topics)
    if camera is not None:
        topic_map = topic_map.with_camera(camera)
    source = RosbagSource(paths, topic_map, join_gap_s=join_gap_s)
    _build(source, out, workers=workers, overwrite=overwrite, seed=seed, mcap=mcap)


def _build(source: Any, out: Path, *, workers: int, overwrite: bool, seed: int, mcap: bool) -> None:
    import dataclasses

    from karnet_data.pipeline import IngestConfig
    from karnet_data.splits import SplitConfig

    from .ingest import run_build  # imported here: ingest.py registers these commands

    config = IngestConfig(split=dataclasses.replace(SplitConfig(), seed=seed))
    run_build(source, config, out, workers=workers, overwrite=overwrite, expected_frames=None, mcap=mcap)
