"""The `karnet ingest highway` command of a recorded highway recipe: what a data card prints to rebuild it."""

from __future__ import annotations

from typing import Any

from karnet_data.config import canonical_json, from_dict, to_dict
from karnet_data.errors import KarnetError
from karnet_data.sources.highway.front_camera import FrontCameraConfig
from karnet_data.sources.highway.rollout import HighwayConfig, highway_ingest_config
from karnet_data.sources.highway.sensors import SensorConfig


def ingest_command(described: dict[str, Any], ingest: dict[str, Any]) -> str | None:
    """The `karnet ingest highway` command that builds this recipe (source and pipeline settings as
    recorded in provenance.json), or None when its settings are not all reachable by the command's flags."""
    try:
        config = from_dict(HighwayConfig, {k: v for k, v in described.items() if k != "name"}, "source")
    except KarnetError:
        return None
    gnss = config.sensors.gnss_sigma_m
    flags = {"episodes": config.episodes, "steps": config.steps, "seed": config.seed, "env": config.env_id}
    by_flags = HighwayConfig(
        env_id=config.env_id,
        start=config.start,
        episodes=config.episodes,
        steps=config.steps,
        seed=config.seed,
        view=config.view,
        front=_front_by_flags(config.front),
        steering_impulse_rad=config.steering_impulse_rad,
        sensors=SensorConfig(gnss_sigma_m=gnss),
    )
    if by_flags != config or canonical_json(to_dict(highway_ingest_config(gnss))) != canonical_json(ingest):
        return None
    view = config.view.replace("_", "-")
    words = " ".join(f"--{k} {v}" for k, v in flags.items())
    pulses = f" --steering-impulse-rad {config.steering_impulse_rad}" if config.steering_impulse_rad else ""
    camera = (
        ""
        if config.front is None
        else "".join(f" --{flag} {getattr(config.front, name)}" for flag, name in FRONT_FLAGS.items())
    )
    return (
        f"karnet ingest highway --out DIR {words} --start {config.start} --view {view}{camera} "
        f"--gnss-sigma-m {gnss}{pulses}"
    )


# The forward camera's settings `ingest highway --view front` takes as flags; the others keep their defaults.
FRONT_FLAGS = {"camera-height-m": "height_m", "camera-pitch-deg": "pitch_deg", "camera-hfov-deg": "hfov_deg"}


def _front_by_flags(front: FrontCameraConfig | None) -> FrontCameraConfig | None:
    """The camera the flags can give: the recorded one's flagged settings, the defaults for the rest (the
    frame size too: no flag sets it, so a recipe of another size has no command)."""
    if front is None:
        return None
    return FrontCameraConfig(**{n: getattr(front, n) for n in FRONT_FLAGS.values()})
