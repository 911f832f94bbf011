"""DAgger (Ross, Gordon and Bagnell, 2011) with the simulator's expert as the teacher.

Behaviour cloning learns from the expert's states only; a learner that drifts meets states no training
frame shows. DAgger closes that gap: round 0 trains the waypoint network on the base dataset (behaviour
cloning); each round r then drives the current policy in the closed loop, mixed with the expert (at each
decision the expert's control with probability beta_r = expert_share * decay^(r-1)), records every
drive with the shadow expert's labels from the states reached (`sources.highway.drive_log`), builds the
aggregate dataset (base episodes + every log so far: `sources.highway.dagger`, a new dataset version
whose card names each log's round, seed and policy), retrains the waypoint network on it from scratch
with the same budget, and scores it on held-out evaluation episodes.

The KARNet stays frozen (the one `--karnet` names): DAgger trains what drives. Seeds: the rounds' drives
draw from a stream of their own (`DAGGER_STREAM`), the evaluation from `episodes.EVAL_STREAM`, and the
evaluation seeds are checked against every training episode of every round.

`run_dagger` returns plain data (the OUT/dagger.json the CLI writes): per round its share, seeds,
dataset version, the mixed drives' own route completion and the evaluation's scores with intervals.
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

from karnet_data.build.pipeline import build_dataset
from karnet_data.config import from_dict, to_dict
from karnet_data.errors import ConfigError
from karnet_data.format.dataset import open_dataset
from karnet_data.records import sha256_file
from karnet_data.sources.highway.dagger import DaggerSource
from karnet_data.sources.highway.drive_log import write_drive_log
from karnet_data.sources.highway.rollout import WINDOW_FRAMES, HighwayConfig
from karnet_data.stages.recipe import recorded_config
from karnet_models.driving.policy import WaypointPolicy
from karnet_models.experiment.closed_loop.environment import DriveConfig, logged_episode
from karnet_models.experiment.closed_loop.episodes import (
    check_disjoint,
    drive_episodes,
    episode_seeds,
    summarise_episodes,
    train_seeds,
)
from karnet_models.experiment.stats import drive_intervals
from karnet_models.training.config import TrainConfig
from karnet_models.training.loop import ProgressFn
from karnet_models.training.waypoints import load_waypoint_net, train_waypoints

log = logging.getLogger(__name__)

DAGGER_STREAM = 0x64616767  # "dagg": the rounds' drives, disjoint from datasets' and evaluation's seeds
RESULTS_FILE = "dagger.json"


@dataclass(frozen=True, kw_only=True)
class DaggerConfig:
    rounds: int = 3  # DAgger rounds after behaviour cloning (round 0)
    episodes: int = 6  # drives recorded per round
    expert_share: float = 0.5  # beta of round 1: the chance that the expert drives a decision
    decay: float = 0.5  # beta_r = expert_share * decay ** (r - 1)
    seed: int = 0  # of the rounds' drives
    eval_episodes: int = 10
    eval_seed: int = 0
    waypoints: TrainConfig = TrainConfig(epochs=None, max_steps=600, batch_size=64, lr=1e-3, eval_every=100)
    workers: int = 1  # processes for each round's dataset build

    def __post_init__(self) -> None:
        if self.rounds < 0 or self.episodes < 1 or self.eval_episodes < 1:
            raise ConfigError("rounds must be >= 0, episodes and eval_episodes >= 1")
        if not (0.0 <= self.expert_share <= 1.0 and 0.0 <= self.decay <= 1.0):
            raise ConfigError(
                f"expert_share and decay must be in 0..1, got {self.expert_share}, {self.decay}"
            )

    def share(self, round_: int) -> float:
        return self.expert_share * self.decay ** (round_ - 1)


def round_seeds(seed: int, round_: int, episodes: int) -> list[int]:
    """The seeds of round `round_`'s drives: their own stream, never a dataset's or an evaluation's."""
    children = np.random.SeedSequence([DAGGER_STREAM, seed, round_]).spawn(episodes)
    return [int(child.generate_state(1)[0]) for child in children]


Notify = Callable[[str], None]
Progress = Callable[[str], ProgressFn | None]


def run_dagger(
    config: DaggerConfig,
    data: Path,
    karnet: Path,
    out: Path,
    *,
    drive: DriveConfig,
    device: str = "auto",
    notify: Notify | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Behaviour cloning, then `config.rounds` DAgger rounds, into OUT/dataset-rNN, OUT/waypoints-rNN and
    OUT/logs (beside the datasets, where `karnet dataset rebuild` looks for their source files); each
    round's policy scored on the same held-out episodes."""
    say, bars = notify or log.info, progress or (lambda _: None)
    base_ds = open_dataset(data)
    base, ingest = _base_recipe(base_ds)
    drive = dataclasses.replace(drive, highway=base)  # the data's camera, rates, sensors and traffic
    evaluation = episode_seeds(config.eval_seed, config.eval_episodes)
    drives = [round_seeds(config.seed, r, config.episodes) for r in range(1, config.rounds + 1)]
    check_disjoint(evaluation, train_seeds(base_ds) + [s for seeds in drives for s in seeds])
    logs_dir = out / "logs"
    shutil.rmtree(logs_dir, ignore_errors=True)  # a rerun records afresh: same arguments, same logs
    logs: list[Path] = []
    rounds = []
    dataset = data
    for r in range(config.rounds + 1):
        if r > 0:
            say(
                f"round {r}: {config.episodes} drives of round {r - 1}'s policy, expert share {config.share(r):.3f}"
            )
            previous = out / f"waypoints-r{r - 1:02d}"
            recorded = _record(previous, drive, drives[r - 1], r, config.share(r), logs_dir, say)
            logs += recorded["logs"]
            dataset = out / f"dataset-r{r:02d}"
            say(f"round {r}: the aggregate dataset ({len(logs)} drive logs + the base episodes)")
            source = DaggerSource.of(base, logs)
            build_dataset(source, ingest, dataset, workers=config.workers, overwrite=True, inputs=logs)
        else:
            recorded = {"logs": [], "route_completion": None, "frames": 0}
        run = out / f"waypoints-r{r:02d}"
        shutil.rmtree(run, ignore_errors=True)  # every round trains afresh, with the same budget
        say(f"round {r}: the waypoint network{' (behaviour cloning)' if r == 0 else ''}")
        fit = train_waypoints(dataset, run, karnet=karnet, train=config.waypoints, device=device,
                              on_progress=bars(f"round {r} waypoints"))  # fmt: skip
        say(f"round {r}: {config.eval_episodes} evaluation episodes")
        results = drive_episodes(_policy(run, r), drive, evaluation)
        records = [dataclasses.asdict(x) for x in results]
        ds = open_dataset(dataset)
        rounds.append({
            "round": r, "expert_share": config.share(r) if r else 1.0, "seeds": drives[r - 1] if r else [],
            "logs": [p.name for p in recorded["logs"]], "log_frames": recorded["frames"],
            "mixed_route_completion": recorded["route_completion"],
            "dataset": str(dataset), "version_id": ds.version_id, "frames": ds.summary()["frames"],
            "waypoint_val_loss": float(fit.best_loss),
            **summarise_episodes(results), **drive_intervals([records]), "records": records,
        })  # fmt: skip
        say(
            f"round {r}: route completion {rounds[-1]['route_completion']:.3f} on {ds.summary()['frames']} frames"
        )
    return {
        "experiment": "dagger", "dagger": to_dict(config), "drive": to_dict(drive), "karnet": str(karnet),
        "base_dataset": {"path": str(data), "version_id": base_ds.version_id}, "eval_seeds": evaluation,
        "rounds": rounds,
    }  # fmt: skip


def _base_recipe(ds: Any) -> tuple[HighwayConfig, Any]:
    """The highway recipe and ingest config of the base dataset: DAgger needs the simulator's expert."""
    source = ds.recipe.source or {}
    if source.get("name") != "highway":
        raise ConfigError(
            f"{ds.where}: DAgger needs a dataset of `karnet ingest highway` (its source is "
            f"{source.get('name')!r}): the simulator's expert labels the drives"
        )
    fields = {k: v for k, v in source.items() if k != "name"}
    base = from_dict(HighwayConfig, fields, f"{ds.where}: provenance.source")
    return base, recorded_config(ds.recipe.config, f"{ds.where}: config")


def _policy(run: Path, round_: int) -> WaypointPolicy:
    net, config = load_waypoint_net(run)
    return WaypointPolicy(net, config.data.normaliser, name=f"round {round_}")


def _record(
    run: Path, drive: DriveConfig, seeds: list[int], round_: int, share: float, into: Path, say: Notify
) -> dict[str, Any]:
    """Drive the policy of `run` from each seed and log it; a drive too short for one training window
    is left out (said). The lineage names the policy by its run and the sha256 of its weights."""
    into.mkdir(parents=True, exist_ok=True)
    policy = _policy(run, round_ - 1)
    lineage = {"round": round_, "policy": str(run), "policy_sha256": sha256_file(run / "best.pt")}
    paths, completion, frames = [], [], 0
    for k, seed in enumerate(seeds):
        result, drive_log = logged_episode(
            policy, drive, seed, expert_share=share, lineage=lineage | {"seed": seed}
        )
        completion.append(result.route_completion)
        if len(drive_log.frames) < WINDOW_FRAMES:
            say(f"round {round_}: drive {k} ended after {len(drive_log.frames)} frames: not logged")
            continue
        path = into / f"round-{round_:02d}-drive-{k:03d}.parquet"
        write_drive_log(drive_log, path)
        paths.append(path)
        frames += len(drive_log.frames)
    return {"logs": paths, "route_completion": float(np.mean(completion)), "frames": frames}
