"""The paper's closed-loop table: KARNet with fusion none / late / early (both state forms) driving through
the waypoint network and the PID, mean ± std over seeds, beside the expert and the straight baselines.

Per seed: the autoencoder; KARNet per state form and fusion mode (fusion none reads no state: trained
once, shared by both forms); the waypoint network on each frozen KARNet; `episodes` closed-loop
episodes of each in highway-env (`closed_loop`), the same episodes for every policy, so every row is
scored on the same traffic and noise. The baselines (`closed_loop.policies.BUILTIN_POLICIES`) involve no
training: driven once, their row has no spread over seeds.

`run_drive_experiment` returns plain data; `drive_report` writes it for people.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from karnet_data.build.episode_cache import EpisodeCache
from karnet_data.config import to_dict
from karnet_data.format.dataset import open_dataset
from karnet_models.driving.policy import WaypointPolicy
from karnet_models.experiment.closed_loop.environment import DriveConfig, EpisodeResult
from karnet_models.experiment.closed_loop.episodes import (
    check_disjoint,
    drive_episodes,
    episode_seeds,
    record_extremes,
    summarise_episodes,
    train_seeds,
)
from karnet_models.experiment.closed_loop.policies import BUILTIN_POLICIES, Policy
from karnet_models.experiment.closed_loop.rl_env import TERMS
from karnet_models.experiment.closed_loop.track import draw_episode_paths
from karnet_models.experiment.dagger import run_dagger
from karnet_models.experiment.profiles import DriveExperimentConfig, RlConfig
from karnet_models.experiment.report import FIGURES
from karnet_models.experiment.reproduce import FUSIONS, STATE_ONLY, Notify, Progress, with_seed
from karnet_models.experiment.rl import train_rl
from karnet_models.experiment.stats import drive_intervals, mean_interval, paired_completion_difference
from karnet_models.karnet import Fusion
from karnet_models.training.loop import ProgressFn
from karnet_models.training.stages import Runtime, train_autoencoder, train_karnet
from karnet_models.training.waypoints import load_waypoint_net, train_waypoints
from karnet_models.windows import StateForm

log = logging.getLogger(__name__)

# A drive's scores (episodes.summarise_episodes): means over the episodes, and infractions per km over
# their total distance.
DRIVE_METRICS = (
    "route_completion", "infractions_per_km", "collisions_per_km", "offroad_per_km", "distance_m",
    "mean_speed_mps",
)  # fmt: skip
PATHS_PICTURE = "paths.png"
RECORD_KEYS = ("seed", "route_completion", "distance_m", "collision", "offroad")  # per episode


def cell_name(fusion: Fusion, state: StateForm) -> str:
    """`none`, or `<fusion>-<state>`: the row's key and its run folders' suffix."""
    return str(fusion) if fusion is Fusion.NONE else f"{fusion}-{state}"


@dataclass(frozen=True)
class _Episodes:
    """The episodes every policy drives: the same seeds in the same closed loop."""

    config: DriveConfig
    seeds: list[int]
    notify: Notify
    mcap: Path | None = None  # where the best and worst episode of each kept policy are written
    workers: int = 1  # processes driving the episodes side by side (`closed_loop.side_by_side`)
    kept: dict[str, list[EpisodeResult]] = field(default_factory=dict)  # seed 0's, for the track picture

    def scores(self, policy: Policy, keep: str | None = None) -> dict[str, Any]:
        """The scores of `policy` on the episodes; `keep` names it in the track picture (and the MCAP)."""
        return _scores(self.drive(policy, keep))

    def drive(self, policy: Policy, keep: str | None = None) -> list[EpisodeResult]:
        """`policy` on the episodes: each episode's result (`scores`' source)."""
        results = drive_episodes(policy, self.config, self.seeds, notify=self.notify, workers=self.workers)
        if keep is not None:
            self.keep(keep, policy, results)
        return results

    def keep(self, name: str, policy: Policy, results: list[EpisodeResult]) -> None:
        self.kept[name] = results
        if self.mcap is not None and not policy.autopilot:
            record_extremes(policy, self.config, results, self.mcap / name.replace(" ", "-"))


def _scores(results: list[EpisodeResult]) -> dict[str, Any]:
    """The metrics of one drive, a non-finite one (per km of no distance) as None: JSON has no inf."""
    summary = summarise_episodes(results)
    out: dict[str, Any] = {}
    for key in DRIVE_METRICS:
        value = float(summary[key])
        out[key] = value if math.isfinite(value) else None
    out["route_completion_per_episode"] = [float(r.route_completion) for r in results]
    out["episode_records"] = [{k: getattr(r, k) for k in RECORD_KEYS} for r in results]
    return out


def with_intervals(values: dict[str, Any], per_seed: list[dict[str, Any]]) -> dict[str, Any]:
    """`values` with the 95 % intervals of route completion and infractions/km over seeds and episodes."""
    return values | drive_intervals([cell["episode_records"] for cell in per_seed])


def aggregate_cells(per_seed: list[dict[str, Any]]) -> dict[str, Any]:
    """{metric}_mean / _std (ddof 1; 0 for one seed) / _per_seed over the seeds' cells; None stays out
    of the mean, and a metric with no value at all is None."""
    out: dict[str, Any] = {}
    for key, first in per_seed[0].items():
        if not (first is None or isinstance(first, (int, float))) or isinstance(first, bool):
            continue
        values = [s[key] for s in per_seed]
        present = [float(v) for v in values if v is not None]
        out[f"{key}_per_seed"] = values
        out[f"{key}_mean"] = float(np.mean(present)) if present else None
        out[f"{key}_std"] = float(np.std(present, ddof=1)) if len(present) > 1 else (0.0 if present else None)
    return out


class _DriveSeed:
    """The runs of one seed, in OUT/runs/seed-N/<run>: ae, karnet-<cell>, waypoints-<cell>."""

    def __init__(
        self, seed: int, config: DriveExperimentConfig, data: Path, runs: Path, runtime: Runtime,
        progress: Progress, cache: EpisodeCache | None = None,
    ) -> None:  # fmt: skip
        self.seed, self.config, self.data, self.runs = seed, config, data, runs
        self.runtime, self.progress, self.cache = runtime, progress, cache

    def _bar(self, what: str) -> ProgressFn | None:
        return self.progress(f"seed {self.seed} {what}")

    def autoencoder(self) -> Path:
        run = self.runs / "ae"
        train_autoencoder(
            self.data, run, train=with_seed(self.config.ae, self.seed), model=self.config.autoencoder,
            runtime=self.runtime, on_progress=self._bar("ae"),
        )  # fmt: skip
        return run

    def cell(self, ae: Path, fusion: Fusion, state: StateForm, episodes: _Episodes) -> dict[str, Any]:
        """KARNet, the waypoint network on it, its episodes: the cell's scores."""
        name = cell_name(fusion, state)
        karnet, waypoints = self.runs / f"karnet-{name}", self.runs / f"waypoints-{name}"
        train_karnet(
            self.data, karnet, ae=ae, fusion=fusion, state=state, train=with_seed(self.config.karnet, self.seed),
            runtime=self.runtime, on_progress=self._bar(f"karnet {name}"),
        )  # fmt: skip
        fit = train_waypoints(
            self.data, waypoints, karnet=karnet, train=with_seed(self.config.waypoints, self.seed),
            device=self.runtime.device, on_progress=self._bar(f"waypoints {name}"),
        )  # fmt: skip
        net, run_config = load_waypoint_net(waypoints)
        policy = WaypointPolicy(net, run_config.data.normaliser, name=f"KARNet {name} seed {self.seed}")
        keep = f"KARNet {name}" if self.seed == 0 else None
        driven = episodes.drive(policy, keep)
        scores = _scores(driven) | {"waypoint_val_loss": float(fit.best_loss)}
        if name in self.config.dagger_cells:
            scores["dagger"] = self.dagger(name, karnet, waypoints, episodes, driven)
        if self.config.rl is not None and name in self.config.rl_cells:
            scores["rl"] = self.rl(name, waypoints, episodes, self.config.rl)
        return scores

    def rl(self, name: str, cloned: Path, episodes: _Episodes, rl: RlConfig) -> dict[str, Any]:
        """RL from the behaviour-cloned `cloned`, scored (before and after) on the table's episodes."""
        config = dataclasses.replace(
            rl,
            seed=self.seed,
            eval_episodes=self.config.episodes,
            eval_seed=self.config.episode_seed,
        )
        episodes.notify(f"seed {self.seed}: RL ({config.algo}, {config.steps} steps) from waypoints-{name}")
        found = train_rl(
            config, cloned, self.runs / f"rl-{name}", drive=episodes.config, device=self.runtime.device
        )
        before, after = found["before"], found["after"]
        out: dict[str, Any] = {
            "reward": after["reward_mean"], "reward_before": before["reward_mean"],
            "route_completion": after["route_completion_mean"],
            "route_completion_before": before["route_completion_mean"],
            "infractions_per_km": after["infractions_per_km_mean"],
            **{f"{t}_reward": after[f"{t}_mean"] for t in TERMS},
        }  # fmt: skip
        out["episode_records"] = [{k: r[k] for k in RECORD_KEYS} for r in after["episodes"]]
        out["episode_records_before"] = [{k: r[k] for k in RECORD_KEYS} for r in before["episodes"]]
        out["episode_rewards"] = [r["reward"] for r in after["episodes"]]
        out["episode_rewards_before"] = [r["reward"] for r in before["episodes"]]
        return out

    def dagger(
        self, name: str, karnet: Path, cloned: Path, episodes: _Episodes, driven: list[EpisodeResult]
    ) -> dict[str, Any]:
        """DAgger from the behaviour-cloned `cloned` (`driven`: its results on the table's episodes, round
        0's), scored on the table's episodes: its last round's scores, and route completion after each
        round (round 0 = behaviour cloning)."""
        config = dataclasses.replace(
            self.config.dagger, seed=self.seed, eval_episodes=self.config.episodes,
            eval_seed=self.config.episode_seed, waypoints=with_seed(self.config.waypoints, self.seed),
            workers=episodes.workers,
        )  # fmt: skip

        def last_round(r: int, policy: Policy, results: list[EpisodeResult], _: DriveConfig) -> None:
            if self.seed == 0 and r == config.rounds:
                episodes.keep(f"KARNet {name} DAgger", policy, results)

        found = run_dagger(
            config, self.data, karnet, self.runs / f"dagger-{name}", drive=episodes.config, cloned=cloned,
            cloned_results=driven, device=self.runtime.device, notify=episodes.notify, progress=self.progress,
            on_round=last_round, cache=self.cache,
        )  # fmt: skip
        last = found["rounds"][-1]
        out: dict[str, Any] = {key: last[key] for key in DRIVE_METRICS}
        out["episode_records"] = [{k: r[k] for k in RECORD_KEYS} for r in last["records"]]
        for row in found["rounds"]:
            out[f"route_completion_round_{row['round']}"] = row["route_completion"]
            out[f"frames_round_{row['round']}"] = row["frames"]
        return out

    def state_only(self, state: StateForm, episodes: _Episodes) -> dict[str, Any]:
        """The waypoint network on the window's EKF states alone (no frame read), driven on the same
        episodes: the part every fused cell holds, so what the images add to it shows."""
        name = f"{STATE_ONLY}_{state}"
        run = self.runs / f"waypoints-{name}"
        fit = train_waypoints(
            self.data, run, karnet=None, state=state, train=with_seed(self.config.waypoints, self.seed),
            device=self.runtime.device, on_progress=self._bar(f"waypoints {name}"),
        )  # fmt: skip
        net, run_config = load_waypoint_net(run)
        label = f"EKF state alone ({state})"
        policy = WaypointPolicy(net, run_config.data.normaliser, name=f"{label} seed {self.seed}")
        driven = episodes.scores(policy, label if self.seed == 0 else None)
        return driven | {"waypoint_val_loss": float(fit.best_loss)}

    def run(self, notify: Notify, episodes: _Episodes) -> dict[str, dict[str, Any]]:
        """{state: {fusion: cell, STATE_ONLY: the states-alone cell}} of this seed."""
        notify(f"seed {self.seed}: autoencoder")
        ae = self.autoencoder()
        out: dict[str, dict[str, Any]] = {}
        shared: dict[str, Any] | None = None
        for state in self.config.states:
            by_mode = out.setdefault(str(state), {})
            for fusion in FUSIONS:
                if fusion is Fusion.NONE and shared is not None:  # images only: one run for every form
                    by_mode[str(fusion)] = shared
                    continue
                notify(f"seed {self.seed}: KARNet {cell_name(fusion, state)}, its waypoints, its episodes")
                by_mode[str(fusion)] = self.cell(ae, fusion, state, episodes)
                if fusion is Fusion.NONE:
                    shared = by_mode[str(fusion)]
            notify(f"seed {self.seed}: the waypoint network on the EKF state alone ({state}), its episodes")
            by_mode[STATE_ONLY] = self.state_only(state, episodes)
        return out


def _by_state(
    config: DriveExperimentConfig, per_seed: list[dict[str, Any]], pick: Callable[[dict[str, Any]], Any]
) -> dict[str, dict[str, Any]]:
    """{state: {mode: the picked cell aggregated over seeds, with intervals}}; a cell `pick` finds in no
    seed (DAgger where it did not run) is left out."""
    out: dict[str, dict[str, Any]] = {}
    for state in map(str, config.states):
        for mode in map(str, FUSIONS):
            cells = [pick(s[state][mode]) for s in per_seed]
            if all(c is not None for c in cells):
                out.setdefault(state, {})[mode] = with_intervals(aggregate_cells(cells), cells)
    return out


def _rl_gains(seeds: list[dict[str, Any]]) -> dict[str, Any]:
    """A cell's RL runs (one a seed): the reward's interval, and RL − its own start paired on the same
    episodes, route completion (issue 23's line: + 0.10) and reward."""
    rewards = [
        [[{"reward": x} for x in r[k]] for r in seeds] for k in ("episode_rewards", "episode_rewards_before")
    ]
    return {
        "reward_ci": mean_interval([r["episode_rewards"] for r in seeds]),
        "minus_before": paired_completion_difference(
            [r["episode_records"] for r in seeds], [r["episode_records_before"] for r in seeds]
        ),
        "reward_minus_before": paired_completion_difference(*rewards, key="reward"),
    }


def run_drive_experiment(
    config: DriveExperimentConfig,
    data: Path,
    out: Path,
    *,
    runtime: Runtime,
    drive: DriveConfig,
    notify: Notify | None = None,
    progress: Progress | None = None,
    mcap: Path | None = None,
    cache: EpisodeCache | None = None,
    workers: int = 1,
) -> dict[str, Any]:
    """Train and drive every cell of every seed on `data` into OUT/runs, in the closed loop `drive`, and
    drive each built-in policy once; results.json's data. OUT/figures/paths.png draws seed 0's episodes
    of every policy on the track; `mcap` gets the best and worst episode of each (MCAP/<policy>/); `cache`
    holds built episodes for DAgger's aggregates (`build.episode_cache`); `workers` processes drive the
    episodes and build DAgger's aggregates (the same numbers for any count)."""
    say = notify or log.info
    bars = progress or (lambda _: None)
    ds = open_dataset(data)  # a DatasetError names the folder before any training starts
    evaluation, trained = episode_seeds(config.episode_seed, config.episodes), train_seeds(ds)
    check_disjoint(evaluation, trained)
    episodes = _Episodes(drive, evaluation, say, mcap=mcap, workers=workers)
    per_seed = []
    for seed in range(config.seeds):
        runs = out / "runs" / f"seed-{seed}"
        shutil.rmtree(runs, ignore_errors=True)  # a rerun trains afresh: same arguments, same numbers
        per_seed.append(_DriveSeed(seed, config, data, runs, runtime, bars, cache).run(say, episodes))
    rows = {}
    for name, make_policy in BUILTIN_POLICIES.items():
        say(f"baseline {name}: {config.episodes} episodes")
        scores = episodes.scores(make_policy(), keep=name)
        rows[name] = with_intervals(scores, [scores])
    figures = out / FIGURES
    figures.mkdir(parents=True, exist_ok=True)
    draw_episode_paths(drive.highway, episodes.kept, figures / PATHS_PICTURE)
    by_state = _by_state(config, per_seed, lambda cell: cell)
    state_only = {
        state: with_intervals(aggregate_cells(cells), cells)
        for state in map(str, config.states)
        if (cells := [s[state][STATE_ONLY] for s in per_seed])
    }
    dagger = _by_state(config, per_seed, lambda cell: cell.get("dagger"))
    rl = _by_state(config, per_seed, lambda cell: cell.get("rl"))
    for state, modes in rl.items():
        for mode, cell in modes.items():
            cell.update(_rl_gains([s[state][mode]["rl"] for s in per_seed]))
    for state, modes in dagger.items():
        for mode, cell in modes.items():
            after = [s[state][mode]["dagger"]["episode_records"] for s in per_seed]
            before = [s[state][mode]["episode_records"] for s in per_seed]
            cell["minus_cloning"] = paired_completion_difference(after, before)
    return {
        "experiment": "drive",
        "seeds": config.seeds,
        "episodes": config.episodes,
        "drive_experiment": to_dict(config),
        "device": runtime.device,
        "dataset": {**ds.summary(), "recipe": ds.provenance},
        "versions": {"torch": torch.__version__, **ds.provenance["versions"]},
        "default_state": str(config.states[0]),
        "drive_by_state": by_state,
        "dagger_by_state": dagger,
        "rl_by_state": rl,
        "state_only_by_state": state_only,
        "dagger_rounds": config.dagger.rounds,
        "baselines": rows,
        "per_seed": per_seed,
        "drive": to_dict(drive),
        "env": drive.highway.env_id,
        "eval_seeds": evaluation,
        "train_seeds": trained,
    }
