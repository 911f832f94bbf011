"""The `karnet ingest highway` command of a recorded highway recipe: what a data card prints to rebuild it."""

from __future__ import annotations

from typing import Any

from karnet_data.config import canonical_json, from_dict, to_dict
from karnet_data.errors import KarnetError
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
        steering_impulse_rad=config.steering_impulse_rad,
        sensors=SensorConfig(gnss_sigma_m=gnss),
    )
    if by_flags != config or canonical_json(to_dict(highway_ingest_config(gnss))) != canonical_json(ingest):
        return None
    view = "heading-up" if config.view == "heading_up" else "world"
    words = " ".join(f"--{k} {v}" for k, v in flags.items())
    pulses = f" --steering-impulse-rad {config.steering_impulse_rad}" if config.steering_impulse_rad else ""
    return f"karnet ingest highway --out DIR {words} --start {config.start} --view {view} --gnss-sigma-m {gnss}{pulses}"
