"""The source of a DAgger round: a highway recipe's expert episodes plus the recorded closed-loop drives.

DAgger (Ross et al., 2011) aggregates: round r's dataset holds the expert's own episodes (the base
recipe, simulated as `ingest highway` simulates them) and every drive log of rounds 1..r
(`drive_log.py`), each a drive the learner steered, labelled by the expert from the states it reached.
A log becomes a drive through the same code as a simulated episode (`HighwayDrive`'s signals: the
virtual sensors over its trajectory, the expert's decisions as labels, its plans as targets), so the
dataset's columns mean the same in both kinds of episode.

The logs are source files: recorded by own name, sha256 and size with their round, seed and lineage
(which policy drove, with what share of expert control), found again by `karnet dataset rebuild`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from karnet_data.config import from_dict, to_dict
from karnet_data.errors import ConfigError, SourceError
from karnet_data.records import SourceFile, sha256_file
from karnet_data.sources.highway.drive_log import read_drive_log, read_log_meta
from karnet_data.sources.highway.rollout import (
    HighwayConfig,
    HighwayDrive,
    HighwaySource,
    _Rollout,
    recipe_seeds,
    trajectory,
)

# What a log must share with the base recipe for its rows to mean the same: the camera, the rates and
# the sensors (the closed loop of `karnet dagger` takes them from the base dataset).
SHARED_FIELDS = (
    "env_id",
    "sim_hz",
    "camera_hz",
    "warmup_s",
    "view",
    "image_px",
    "front",
    "scaling_px_per_m",
    "sensors",
)


@dataclass(frozen=True)
class LoggedEpisode:
    """A drive log as a dataset records it, and where it lies on this machine."""

    file: SourceFile
    seed: int
    round: int
    lineage: dict[str, Any]
    path: Path

    @classmethod
    def of(cls, path: Path) -> LoggedEpisode:
        meta = read_log_meta(path)
        lineage = dict(meta.get("lineage", {}))
        file = SourceFile(path.name, sha256_file(path), path.stat().st_size)
        return cls(file, int(meta["seed"]), int(lineage.get("round", 1)), lineage, path)

    def described(self, drive: str) -> dict[str, Any]:
        f = self.file
        return {"drive": drive, "name": f.name, "sha256": f.sha256, "size": f.size, "seed": self.seed,
                "round": self.round, "lineage": self.lineage}  # fmt: skip


class LoggedDrive(HighwayDrive):
    """One drive log as a drive of the pipeline: its trajectory, frames, the expert's labels. It is
    `train_only` (`stages.splits.plan_splits`): a learner's drive is training data, and the base episodes
    keep the validation and test splits of the base dataset, so every round is scored on the same ones."""

    train_only = True

    def __init__(self, config: HighwayConfig, index: int, episode: LoggedEpisode) -> None:
        super().__init__(config, index, episode.seed)
        self.episode = episode

    @property
    def drive_id(self) -> str:
        env = self.config.env_id.split("-v")[0]
        return f"{env}-s{self.config.seed}-r{self.episode.round:02d}-e{self.index:04d}"

    def source_files(self) -> list[SourceFile]:
        return [self.episode.file]

    def input_paths(self) -> tuple[Path, ...]:
        return (self.episode.path,)

    def cache_key(self) -> dict[str, Any]:
        f = self.episode.file  # its name too: the episode records it
        return super().cache_key() | {"log": [f.name, f.sha256, f.size], "round": self.episode.round}

    def rollout(self) -> _Rollout:
        if self._rollout is None:
            log = read_drive_log(self.episode.path)
            decisions = np.column_stack([-log.decisions[:, 0], log.decisions[:, 1]])  # ROS axes
            self._rollout = _Rollout(
                trajectory(log.state, self.config, 1.0 / self.config.sim_hz), log.frame_steps, log.frames,
                log.crashed, log.lane_change.astype(np.int8), decisions, log.plans,
            )  # fmt: skip
        return self._rollout

    def __getstate__(self) -> dict[str, Any]:
        return super().__getstate__() | {"episode": self.episode}


class DaggerSource:
    name = "dagger"

    def __init__(self, base: HighwayConfig, logs: Sequence[LoggedEpisode]) -> None:
        self.base = base
        self.logs = sorted(logs, key=lambda e: (e.round, e.file.name, e.file.sha256))
        for episode in self.logs:
            _check_shared(base, episode)

    @classmethod
    def of(cls, base: HighwayConfig, paths: Sequence[Path]) -> DaggerSource:
        return cls(base, [LoggedEpisode.of(p) for p in paths])

    def _logged(self) -> list[LoggedDrive]:
        return [LoggedDrive(self.base, i, e) for i, e in enumerate(self.logs)]

    def drives(self) -> list[HighwayDrive]:
        drives = [*HighwaySource(self.base).drives(), *self._logged()]
        return sorted(drives, key=lambda d: d.drive_id)

    def describe(self) -> dict[str, Any]:
        return {
            "base": HighwaySource(self.base).describe(),
            "files": [d.episode.described(d.drive_id) for d in self._logged()],
        }


def source_from_description(described: dict[str, Any], located: Mapping[str, Path]) -> DaggerSource:
    """Rebuild a DaggerSource from its `describe()` output and where its logs were found (its factory in
    `sources.registry`)."""
    base = from_dict(HighwayConfig, described["base"], "provenance.source.base")
    logs = []
    for f in described["files"]:
        path = located.get(str(f["sha256"]))
        if path is None:
            raise SourceError(
                f"drive log {f['name']} (sha256 {str(f['sha256'])[:12]}) not found; pass --sources DIR"
            )
        file = SourceFile(str(f["name"]), str(f["sha256"]), int(f["size"]))
        logs.append(LoggedEpisode(file, int(f["seed"]), int(f["round"]), dict(f["lineage"]), path))
    return DaggerSource(base, logs)


def dagger_seeds(described: dict[str, Any]) -> list[int]:
    """Every episode seed a DAgger dataset holds: the base recipe's, then each log's."""
    base = from_dict(HighwayConfig, described["base"], "provenance.source.base")
    return [*recipe_seeds(base), *(int(f["seed"]) for f in described["files"])]


def _check_shared(base: HighwayConfig, episode: LoggedEpisode) -> None:
    recorded = episode.lineage.get("highway")
    if recorded is None:
        return
    wanted = json.loads(json.dumps(to_dict(base)))  # as the log's JSON holds it (lists, not tuples)
    differs = [k for k in SHARED_FIELDS if k in recorded and recorded[k] != wanted.get(k)]
    if differs:
        raise ConfigError(
            f"{episode.path}: recorded with other {', '.join(differs)} than the base dataset; "
            "record it again from a policy trained on this dataset"
        )
