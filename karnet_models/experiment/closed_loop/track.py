"""The track with each policy's paths: where every closed-loop episode went, and where it ended.

The lanes' borders come from the environment's own road network (each lane sampled every metre on both
edges), in highway-env's coordinates like the paths (`EpisodeResult.path`), so nothing is re-projected.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from karnet_data.records import FloatArray
from karnet_data.sources.highway.rollout import HighwayConfig, make_env, restored_vehicle_classes
from karnet_models.experiment.closed_loop.environment import EpisodeResult
from karnet_models.plots import track_paths


def track_borders(highway: HighwayConfig) -> list[FloatArray]:
    """(n, 2) polylines of both edges of every lane of the environment's road."""
    with restored_vehicle_classes():
        env = make_env(highway)
        try:
            env.reset(seed=0)
            lanes = env.unwrapped.road.network.lanes_list()
            lines = []
            for lane in lanes:
                s = np.linspace(0.0, float(lane.length), max(int(lane.length), 2))
                for side in (-0.5, 0.5):
                    lines.append(np.array([lane.position(x, side * lane.width_at(x)) for x in s], np.float64))
        finally:
            env.close()
    return lines


def draw_episode_paths(
    highway: HighwayConfig, episodes: Mapping[str, Sequence[EpisodeResult]], path: Path
) -> Path:
    """One panel per policy: the track, each episode's path, a cross where it crashed or left the road."""
    panels = {
        name: [(r.path, r.collision or r.offroad) for r in results] for name, results in episodes.items()
    }
    track_paths(track_borders(highway), panels, path)
    return path
