"""The closed loop's camera: the view of the dataset a policy learned from (`--view front` included)."""

from __future__ import annotations

from pathlib import Path

from karnet_data.build.pipeline import build_dataset
from karnet_data.format.dataset import open_dataset
from karnet_data.sources.highway.front_camera import FrontCameraConfig
from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource, highway_ingest_config
from karnet_models.experiment.closed_loop.environment import DriveConfig, Step, run_episode
from karnet_models.experiment.closed_loop.episodes import dataset_camera
from karnet_models.experiment.closed_loop.policies import BUILTIN_POLICIES


def test_the_closed_loop_drives_with_the_camera_of_the_policys_dataset(tmp_path: Path) -> None:
    build_dataset(
        HighwaySource(HighwayConfig(episodes=1, steps=6, view="front")),
        highway_ingest_config(),
        tmp_path / "hw",
    )
    config = dataset_camera(DriveConfig(time_limit_s=0.5), open_dataset(tmp_path / "hw"))
    assert config.highway.view == "front" and config.highway.front == FrontCameraConfig()
    seen: list[Step] = []
    run_episode(BUILTIN_POLICIES["straight"](), config, seed=1, record=seen.append)
    sky = FrontCameraConfig().sky_shade
    assert seen and all((step.frame[:40] == sky).all() for step in seen)  # a forward view, not top-down
