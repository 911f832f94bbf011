"""What `karnet reproduce` runs on: the data of each profile, the closed loop of `--drive`, the dataset.

The experiment layer chains the two libraries here: karnet_data builds (or reuses) the highway dataset
of a recipe, which the experiments (`reproduce`, `drive_table`) then train and score on.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from karnet_data.build.episode_cache import EpisodeCache
from karnet_data.build.pipeline import build_dataset, planned_recipe_id
from karnet_data.format.dataset import open_dataset
from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource, highway_ingest_config
from karnet_models.experiment.closed_loop.environment import DriveConfig
from karnet_models.experiment.reproduce import Notify

# --drive: the recipe's autopilot also gets steering impulses (sources.highway.perturb), so that the data
# hold drifts and the autopilot's recoveries. Measured with an images-only KARNet (5 episodes): route
# completion 0.14 without impulses, 0.41 with impulses up to 0.25 rad, 0.26 with up to 0.4 rad.
DRIVE_STEERING_IMPULSE_RAD = 0.25


# --standard: enough test data to trust a class: 70 episodes of 5 s give the 70/15/15 split at least 10
# test episodes (the splitter puts every class the data has into every split), each starting at its own
# point of the track; 7,000 frames in all.
STANDARD_DATA = HighwayConfig(episodes=70, steps=100)


def highway_recipe(profile: str) -> HighwayConfig:
    """The data of a run: the default recipe (12 episodes x 300 frames) for --quick, STANDARD_DATA for
    --standard, else 30 x 400 (the paper profile, for a GPU)."""
    if profile == "quick":
        return HighwayConfig()
    return STANDARD_DATA if profile == "standard" else HighwayConfig(episodes=30, steps=400)


def drive_recipe(profile: str) -> HighwayConfig:
    """The data of `--drive`: `highway_recipe` with the autopilot's steering perturbed; --standard's is
    --quick's (12 episodes x 15 s, each from its own point of the track), because every DAgger round
    encodes its whole aggregate again, and DAgger's own drives are the data that make it drive."""
    recipe = highway_recipe("quick" if profile == "standard" else profile)
    return dataclasses.replace(recipe, steering_impulse_rad=DRIVE_STEERING_IMPULSE_RAD)


def transfer_recipe(profile: str, fps: float) -> HighwayConfig:
    """The sim data `reproduce --data` pretrains on when no --pretrain-data is given: `highway_recipe` seen
    by the forward camera (the view that looks like a dashcam's), at the real data's camera rate where the
    simulator can render it (a divisor of its 100 Hz), else at 20 Hz."""
    rate = round(fps)
    camera_hz = rate if rate > 0 and abs(fps - rate) < 0.05 and 100 % rate == 0 else 20
    return dataclasses.replace(highway_recipe(profile), view="front", camera_hz=camera_hz)


def closed_loop_recipe() -> DriveConfig:
    """The closed loop of `--drive`, the same for every profile: `DriveConfig`'s defaults, those of
    `karnet eval-drive`."""
    return DriveConfig()


def episode_cache(out: Path) -> EpisodeCache:
    """OUT/episode-cache: the episodes of `--drive`'s dataset, which every DAgger round's aggregate holds
    again (restored from it instead of simulated again: `build.episode_cache`)."""
    return EpisodeCache(out / "episode-cache")


def dataset_for(
    data: HighwayConfig,
    out: Path,
    notify: Notify,
    workers: int,
    name: str = "dataset",
    cache: EpisodeCache | None = None,
) -> Path:
    """Reuse OUT/<name> when its recipe id is the planned one; otherwise (re)build it, keeping its
    episodes in `cache` (emptied first: it holds the episodes of this dataset, no older one's)."""
    path = out / name
    source, ingest = HighwaySource(data), highway_ingest_config()
    planned = planned_recipe_id(source, ingest)
    if (path / "meta" / "manifest.json").is_file():
        if open_dataset(path).recipe_id == planned:
            notify(f"reusing the dataset in {path} (recipe {planned[:12]})")
            return path
        notify(f"{path} has another recipe: rebuilding it")
    else:
        notify(f"building the dataset in {path} (recipe {planned[:12]})")
    if cache is not None:
        cache.clear()
    build_dataset(source, ingest, path, workers=workers, overwrite=True, cache=cache)
    return path
