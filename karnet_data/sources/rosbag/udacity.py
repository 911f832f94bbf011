"""The Udacity preset: the ROS bag source with the topic map shipped in `topic_maps/udacity.toml`.

What the map encodes (facts in `reference/udacity.md`): steering ratio 14.8 (wheel to road-wheel
angle), the camera choice `center | left | right` with left and center swapped in the `2016-10-25*`
bags, GNSS `/fix` preferred over `/vehicle/gps/fix`, IMU `/vehicle/imu/data_raw` or `/imu/data`,
acceleration from `/vehicle/brake_info_report.accel_over_ground` when present and otherwise the
smoothed derivative of the speed (`/vehicle/twist`, else `steering_report.speed`).
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

from karnet_data.sources.rosbag.source import RosbagSource, bag_inputs, expected_files
from karnet_data.sources.rosbag.topic_map import TopicMap, parse_topic_map
from karnet_data.stages.frame_pool import IngestDrive

CAMERAS = ("center", "left", "right")
STEERING_RATIO = 14.8  # also in the map; kept here for readers and tests


def udacity_topic_map(camera: str = "center") -> TopicMap:
    """The shipped Udacity topic map with `camera` selected."""
    text = resources.files("karnet_data").joinpath("topic_maps/udacity.toml").read_text("utf-8")
    return parse_topic_map(tomllib.loads(text), where="karnet_data/topic_maps/udacity.toml").with_camera(
        camera
    )


class UdacitySource:
    """Udacity bags (files or folders): one drive per folder and time group of bags."""

    name = "udacity"

    def __init__(
        self,
        inputs: Sequence[Path | str],
        *,
        camera: str = "center",
        join_gap_s: float = 5.0,
        topic_map: TopicMap | None = None,
        recorded_drives: Mapping[str, Sequence[Path]] | None = None,
        expected_sha256: dict[str, str] | None = None,
    ) -> None:
        self.camera = camera
        self._bags = RosbagSource(
            inputs,
            topic_map.with_camera(camera) if topic_map else udacity_topic_map(camera),
            join_gap_s=join_gap_s,
            recorded_drives=recorded_drives,
            expected_sha256=expected_sha256,
        )

    @property
    def topic_map(self) -> TopicMap:
        return self._bags.topic_map

    def drives(self) -> list[IngestDrive]:
        return self._bags.drives()

    def describe(self) -> dict[str, Any]:
        return {"camera": self.camera, **self._bags.describe()}


def source_from_description(described: dict[str, Any], located: Mapping[str, Path]) -> UdacitySource:
    """Rebuild from `describe()`: the recorded map (not today's preset), drives and digests (its factory
    in `sources.registry`)."""
    drives = bag_inputs(described, located)
    return UdacitySource(
        [p for paths in drives.values() for p in paths],
        camera=str(described["camera"]),
        join_gap_s=float(described["join_gap_s"]),
        # partial: a recorded map is rebuilt as it was, even if today's checks would refuse it
        topic_map=parse_topic_map(described["topic_map"], "recorded topic map", partial=True),
        recorded_drives=drives,
        expected_sha256=expected_files(described),
    )


__all__ = ["CAMERAS", "STEERING_RATIO", "UdacitySource", "udacity_topic_map"]
