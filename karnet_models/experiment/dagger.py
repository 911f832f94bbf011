"""DAgger (Ross, Gordon and Bagnell, 2011) with the simulator's expert as the teacher.

Behaviour cloning learns from the expert's states only; a learner that drifts meets states no training
frame shows. DAgger closes that gap: round 0 trains the waypoint network on the base dataset (behaviour
cloning); each round r then drives the current policy in the closed loop, mixed with the expert (at each
decision the expert's control with probability beta_r = expert_share * decay^(r-1)), records every
drive with the shadow expert's labels from the states reached (`sources.highway.drive_log`), builds the
aggregate dataset (base episodes + every log so far: `sources.highway.dagger`, a new dataset version
whose card names each log's round, seed and policy; the logs are train only, the base episodes keep the
base dataset's splits, so every round validates on the same frames), retrains the waypoint network on it from scratch
with the same budget, and scores it on held-out evaluation episodes.

The KARNet stays frozen (the one `--karnet` names): DAgger trains what drives. Seeds: the rounds' drives
draw from a stream of their own (`DAGGER_STREAM`), the evaluation from `episodes.EVAL_STREAM`, and the
evaluation seeds are checked against every training episode of every round.

`run_dagger` returns plain data (the OUT/dagger.json the CLI writes): per round its share, seeds,
dataset version, the mixed drives' own route completion and the evaluation's scores with intervals
(the rounds between cloning and the last on the first `round_eval_episodes` episodes, where set).
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from karnet_data.build.episode_cache import EpisodeCache
from karnet_data.build.pipeline import build_dataset
from karnet_data.config import to_dict
from karnet_data.errors import ConfigError
from karnet_data.format.dataset import open_dataset
from karnet_data.records import sha256_file
from karnet_data.sources.highway.dagger import DaggerSource
from karnet_data.sources.highway.drive_log import DriveLog, write_drive_log
from karnet_data.sources.highway.rollout import WINDOW_FRAMES, HighwayConfig
from karnet_data.stages.recipe import IngestConfig, recorded_config
from karnet_models.driving.policy import WaypointPolicy
from karnet_models.experiment.closed_loop.environment import DriveConfig, EpisodeResult, logged_episode
from karnet_models.experiment.closed_loop.episodes import (
    check_disjoint,
    drive_episodes,
    episode_seeds,
    highway_recipe_of,
    summarise_episodes,
    train_seeds,
)
from karnet_models.experiment.closed_loop.policies import Policy
from karnet_models.experiment.closed_loop.side_by_side import run_side_by_side
from karnet_models.experiment.profiles import DaggerConfig
from karnet_models.experiment.stats import drive_intervals, paired_completion_difference
from karnet_models.training.loop import ProgressFn
from karnet_models.training.waypoints import load_waypoint_net, train_waypoints

log = logging.getLogger(__name__)

DAGGER_STREAM = 0x64616767  # "dagg": the rounds' drives, disjoint from datasets' and evaluation's seeds
RESULTS_FILE = "dagger.json"
MARKER = ".karnet-dagger"


def round_seeds(seed: int, round_: int, episodes: int) -> list[int]:
    """The seeds of round `round_`'s drives: their own stream, never a dataset's or an evaluation's."""
    children = np.random.SeedSequence([DAGGER_STREAM, seed, round_]).spawn(episodes)
    return [int(child.generate_state(1)[0]) for child in children]


Notify = Callable[[str], None]
Progress = Callable[[str], ProgressFn | None]
RoundResults = Callable[[int, Policy, list[EpisodeResult], DriveConfig], None]


def run_dagger(
    config: DaggerConfig,
    data: Path,
    karnet: Path,
    out: Path,
    *,
    drive: DriveConfig,
    device: str = "auto",
    cloned: Path | None = None,
    cloned_results: list[EpisodeResult] | None = None,
    notify: Notify | None = None,
    progress: Progress | None = None,
    on_round: RoundResults | None = None,
    cache: EpisodeCache | None = None,
) -> dict[str, Any]:
    """Behaviour cloning (or the waypoint run `cloned`, trained on `data` with `karnet`), then
    `config.rounds` DAgger rounds, into OUT/dataset-rNN, OUT/waypoints-rNN and OUT/logs (beside the
    datasets, where `karnet dataset rebuild` looks for their source files); each round's policy scored
    on the same held-out episodes (the middle rounds on the first `round_eval_episodes` of them);
    `on_round(r, policy, results, drive)` sees each round's evaluation.
    `cloned_results`: `cloned`'s own results on those episodes, already driven (the drive table's), so
    round 0 is not driven twice. `cache`: where the aggregates keep and find their built episodes (the
    base episodes and the logs every round holds again; default a fresh OUT/episode-cache)."""
    base_ds = open_dataset(data)
    base, ingest = _base_recipe(base_ds)
    claim(out)
    drive = dataclasses.replace(drive, highway=base)  # the data's camera, rates, sensors and traffic
    evaluation = episode_seeds(config.eval_seed, config.eval_episodes)
    drives = [round_seeds(config.seed, r, config.episodes) for r in range(1, config.rounds + 1)]
    check_disjoint(evaluation, train_seeds(base_ds) + [s for seeds in drives for s in seeds])
    shutil.rmtree(out / "logs", ignore_errors=True)  # a rerun records afresh: same arguments, same logs
    if cache is None:
        cache = EpisodeCache(out / "episode-cache")
        cache.clear()  # a rerun builds afresh, as it records afresh
    rounds = _Rounds(
        config, karnet, out, drive, evaluation, device, notify or log.info, progress, on_round, cache
    )
    run = cloned or rounds.train(0, data)
    driven = cloned_results if cloned is not None else None
    results: list[dict[str, Any]] = [rounds.score(0, data, run, [], [], driven) | {"log_frames": 0}]
    logs: list[Path] = []
    for r in range(1, config.rounds + 1):
        recorded, frames = rounds.record(r, run, drives[r - 1])
        logs += recorded
        dataset = rounds.aggregate(r, DaggerSource.of(base, logs), ingest)
        run = rounds.train(r, dataset)
        row: dict[str, Any] = rounds.score(r, dataset, run, drives[r - 1], recorded) | {"log_frames": frames}
        cloning = results[0]["records"][: len(row["records"])]  # the same episodes, in the same order
        assert [x["seed"] for x in cloning] == [x["seed"] for x in row["records"]]
        results.append(row | {"minus_cloning": paired_completion_difference([row["records"]], [cloning])})
    return {
        "experiment": "dagger", "dagger": _recorded(config), "drive": to_dict(drive), "karnet": str(karnet),
        "base_dataset": {"path": str(data), "version_id": base_ds.version_id}, "eval_seeds": evaluation,
        "rounds": results,
    }  # fmt: skip


@dataclass(frozen=True)
class _Rounds:
    """What each round does: record drives, build the aggregate, train, score."""

    config: DaggerConfig
    karnet: Path
    out: Path
    drive: DriveConfig
    evaluation: list[int]
    device: str
    say: Notify
    bars: Progress | None
    on_round: RoundResults | None
    cache: EpisodeCache

    def record(self, r: int, run: Path, seeds: list[int]) -> tuple[list[Path], int]:
        """Drive the policy of `run` (round r - 1's) from each seed and log it: the logs and their frames.
        A drive too short for one training window is left out (said). The lineage names the policy by its
        run and the sha256 of its weights."""
        share = self.config.share(r)
        self.say(f"round {r}: {len(seeds)} drives of round {r - 1}'s policy, expert share {share:.3f}")
        into = self.out / "logs"
        into.mkdir(parents=True, exist_ok=True)
        policy = _policy(run, r - 1)
        lineage = {
            "round": r,
            "policy": run.name,
            "policy_sha256": sha256_file(run / "best.pt"),
        }  # no path: ids must not depend on where runs lie
        paths, frames = [], 0
        jobs = [(self.drive, seed, share, lineage | {"seed": seed}) for seed in seeds]
        for k, drive_log in enumerate(run_side_by_side(_drive_log, policy, jobs, self.config.workers)):
            if len(drive_log.frames) < WINDOW_FRAMES:
                self.say(f"round {r}: drive {k} ended after {len(drive_log.frames)} frames: not logged")
                continue
            paths.append(self.out / "logs" / f"round-{r:02d}-drive-{k:03d}.parquet")
            write_drive_log(drive_log, paths[-1])
            frames += len(drive_log.frames)
        return paths, frames

    def aggregate(self, r: int, source: DaggerSource, ingest: IngestConfig) -> Path:
        dataset = self.out / f"dataset-r{r:02d}"
        self.say(f"round {r}: the aggregate dataset ({len(source.logs)} drive logs + the base episodes)")
        logs = [e.path for e in source.logs]
        build_dataset(
            source,
            ingest,
            dataset,
            workers=self.config.workers,
            overwrite=True,
            inputs=logs,
            cache=self.cache,
        )
        return dataset

    def train(self, r: int, dataset: Path) -> Path:
        run = self.out / f"waypoints-r{r:02d}"
        shutil.rmtree(run, ignore_errors=True)  # every round trains afresh, with the same budget
        self.say(f"round {r}: the waypoint network{' (behaviour cloning)' if r == 0 else ''}")
        bar = self.bars(f"round {r} waypoints") if self.bars else None
        train_waypoints(
            dataset, run, karnet=self.karnet, train=self.config.waypoints, device=self.device, on_progress=bar
        )
        return run

    def score(
        self,
        r: int,
        dataset: Path,
        run: Path,
        seeds: list[int],
        logs: list[Path],
        driven: list[EpisodeResult] | None = None,
    ) -> dict[str, Any]:
        """Round r's row: its data, and its policy on the evaluation episodes (`driven`: those results,
        where its policy has been driven on them already)."""
        policy = _policy(run, r)
        evaluation = self.evaluation[: self.config.scored_episodes(r)]
        if driven is None or [x.seed for x in driven] != evaluation:
            self.say(f"round {r}: {len(evaluation)} evaluation episodes")
            driven = drive_episodes(policy, self.drive, evaluation, workers=self.config.workers)
        results = driven
        if self.on_round is not None:
            self.on_round(r, policy, results, self.drive)
        records = [x.record() for x in results]
        ds = open_dataset(dataset)
        row = {
            "round": r, "expert_share": self.config.share(r) if r else 1.0, "seeds": seeds,
            "logs": [p.name for p in logs], "dataset": str(dataset), "version_id": ds.version_id,
            "frames": ds.summary()["frames"], "run": str(run),
            **summarise_episodes(results), **drive_intervals([records]), "records": records,
        }  # fmt: skip
        self.say(f"round {r}: route completion {row['route_completion']:.3f} ({row['frames']} frames)")
        return row


def _recorded(config: DaggerConfig) -> dict[str, Any]:
    """The config as dagger.json records it: without `workers`, which changes no result."""
    return {k: v for k, v in to_dict(config).items() if k != "workers"}


def _drive_log(
    policy: Policy, drive: DriveConfig, seed: int, share: float, lineage: dict[str, Any]
) -> DriveLog:
    """One recorded drive (a `side_by_side` job)."""
    return logged_episode(policy, drive, seed, expert_share=share, lineage=lineage)[1]


def claim(out: Path) -> None:
    """Make `out` a DAgger folder: new, empty, or one an earlier run marked (whose logs, datasets and runs
    a rerun replaces); anything else is refused, so no one's files are removed."""
    marker = out / MARKER
    if out.exists() and not marker.is_file() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(f"{out}: exists and is not a `karnet dagger` folder; choose a new --out")
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text("written by karnet dagger: its reruns replace this folder's logs, datasets and runs\n")


def _base_recipe(ds: Any) -> tuple[HighwayConfig, IngestConfig]:
    """The highway recipe and ingest config of the base dataset: DAgger needs the simulator's expert."""
    name = (ds.recipe.source or {}).get("name")
    base = highway_recipe_of(ds) if name == "highway" else None
    if base is None:
        raise ConfigError(
            f"{ds.where}: DAgger needs a dataset of `karnet ingest highway` (its source is "
            f"{name!r}): the simulator's expert labels the drives"
        )
    return base, recorded_config(ds.recipe.config, f"{ds.where}: config")


def _policy(run: Path, round_: int) -> WaypointPolicy:
    net, config = load_waypoint_net(run)
    return WaypointPolicy(net, config.data.normaliser, name=f"round {round_}")
