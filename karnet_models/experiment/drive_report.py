"""The report of `karnet reproduce --drive`: OUT/results.json, OUT/report.md and the pictures it links.

The headline is route completion (the share of the fixed route driven before a collision, leaving the
road or the time limit), mean ± std over seeds, beside the expert (the dataset's own driver) and the
wheel held straight (what a model must beat to show it steers at all).
"""

from __future__ import annotations

import csv
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from karnet_data.config import canonical_json
from karnet_models.experiment.drive_table import PATHS_PICTURE
from karnet_models.experiment.profiles import DaggerConfig
from karnet_models.experiment.report import FIGURES, data_lines, rerun_lines
from karnet_models.experiment.stats import dagger_sentence, difference_sentence, paired_completion_difference
from karnet_models.plots import dagger_curve, reward_curves
from karnet_models.training.waypoints import WAYPOINTS_PICTURE

MODES = {"none": "no EKF state", "late": "late fusion", "early": "early fusion"}
BASELINES = {
    "expert": "expert: highway-env's IDM/MOBIL autopilot (the dataset's driver)",
    "oracle": "oracle: the expert's lane-centre plan through the models' PID",
    "copycat": "copycat: the car's current arc extended, through the PID",
    "straight": "straight: the wheel held at 0, speed held",
}
TABLE = "drive_table"  # results.json key of the table's text, as report.md shows it


def _number(values: dict[str, Any], key: str, digits: int, spread: bool) -> str:
    mean = values.get(f"{key}_mean", values.get(key))
    if mean is None:
        return "n/a"
    text = f"{mean:.{digits}f}"
    std = values.get(f"{key}_std")
    return f"{text} ± {std:.{digits}f}" if spread and std is not None else text


def _rows(results: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """(label, values) of every row: the baselines, then KARNet (none once, then per state form)."""
    names = sorted(
        results["baselines"], key=lambda n: list(BASELINES).index(n) if n in BASELINES else len(BASELINES)
    )
    rows = [(BASELINES.get(name, name), results["baselines"][name]) for name in names]  # BASELINES' order
    states = [
        results["default_state"],
        *(s for s in results["drive_by_state"] if s != results["default_state"]),
    ]
    for state in states:
        for mode in MODES:  # none, late, early (results.json holds its keys sorted)
            values = results["drive_by_state"][state][mode]
            if mode == "none" and state != results["default_state"]:
                continue  # reads no state: the same run as in the default form
            label = f"KARNet, {MODES[mode]}" + ("" if mode == "none" else f" ({state})")
            rows.append((label, values))
            dagger = results.get("dagger_by_state", {}).get(state, {}).get(mode)
            if dagger is not None:
                rows.append((f"{label}, after {results['dagger_rounds']} DAgger rounds", dagger))
        alone = results.get("state_only_by_state", {}).get(state)
        if alone is not None:  # the part every fused cell of this form holds
            rows.append((f"EKF state alone ({state}), no frames", alone))
    return rows


def _interval(values: dict[str, Any], key: str, digits: int) -> str:
    low_high = values.get(f"{key}_ci")
    if not low_high or any(v is None or v != v or v == float("inf") for v in low_high):
        return ""
    return f"[{low_high[0]:.{digits}f}, {low_high[1]:.{digits}f}]"


def drive_table(results: dict[str, Any]) -> list[str]:
    """The closed-loop table in Markdown."""
    lines = [
        "| policy | route completion | 95 % interval | infractions / km | 95 % interval | collisions / km "
        "| offroad / km | distance m | speed m/s | waypoint val L1 |",
        "|---|---:|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    for label, values in _rows(results):
        trained = "route_completion_mean" in values
        spread = trained and results["seeds"] > 1  # one seed has no spread to show
        cells = [
            _number(values, "route_completion", 3, spread),
            _interval(values, "route_completion", 3),
            _number(values, "infractions_per_km", 2, spread),
            _interval(values, "infractions_per_km", 2),
            _number(values, "collisions_per_km", 2, spread),
            _number(values, "offroad_per_km", 2, spread),
            _number(values, "distance_m", 1, spread),
            _number(values, "mean_speed_mps", 2, spread),
            _number(values, "waypoint_val_loss", 3, spread) if trained else "",
        ]
        lines.append(f"| {label} | {' | '.join(cells)} |")
    return lines


def dagger_lines(results: dict[str, Any], figures: Path) -> list[str]:
    """Route completion after each DAgger round (round 0: behaviour cloning) per cell, its gain over
    cloning on the same episodes, and the curve of that gain."""
    default = results.get("default_state")
    cells = [(f"{mode} ({state})", state, mode) for state, modes in results.get("dagger_by_state", {}).items()
             for mode in MODES if mode in modes and (mode != "none" or state == default)]  # fmt: skip
    if not cells:
        return []
    rounds = range(results["dagger_rounds"] + 1)
    lines = [
        "## DAgger: route completion after each round",
        "",
        "Round 0 is behaviour cloning; each round adds drives of the last round's policy (mixed with the",
        "expert), labelled by the expert from the states they reached, and retrains from scratch with the",
        "same budget. Mean over seeds; the frames are the aggregate dataset's; in brackets the gain over",
        "behaviour cloning on the same episodes.",
        *_subset_sentence(results),
        "",
        "| KARNet | " + " | ".join(f"round {r}" for r in rounds) + " |",
        "|---|" + "---:|" * len(rounds),
    ]
    gains = {}
    for label, state, mode in cells:
        values = results["dagger_by_state"][state][mode]
        gains[label] = round_gains(results, state, mode)
        cols = [f"{_number(values, f'route_completion_round_{r}', 3, False)} ({gain:+.3f}; "
                f"{_number(values, f'frames_round_{r}', 0, False)} frames)"
                for r, gain in zip(rounds, gains[label], strict=True)]  # fmt: skip
        lines.append(f"| {label} | " + " | ".join(cols) + " |")
    lines += ["", "Paired on the same episodes (seeds, then episodes resampled; 95 % intervals):", ""]
    lines += [
        f"- {dagger_sentence(label, results['dagger_by_state'][state][mode]['minus_cloning'])}"
        for label, state, mode in cells
    ]
    dagger_curve(gains, figures / "dagger.png")
    return [
        *lines,
        "",
        f"![route completion gained over behaviour cloning, by DAgger round]({FIGURES}/dagger.png)",
        "",
    ]


def scored_episodes(results: dict[str, Any], round_: int) -> int:
    """How many of the table's episodes (the first ones) DAgger round `round_` was scored on."""
    episodes = results["episodes"]
    fewer = results.get("drive_experiment", {}).get("dagger", {}).get("round_eval_episodes")
    config = DaggerConfig(
        rounds=results["dagger_rounds"], eval_episodes=episodes,
        round_eval_episodes=None if fewer is None else min(fewer, episodes),
    )  # fmt: skip
    return config.scored_episodes(round_)


def round_gains(results: dict[str, Any], state: str, mode: str) -> list[float]:
    """Per round, the mean over seeds of its route completion minus behaviour cloning's on the same
    episodes (a round scored on the first n episodes against cloning's first n): round 0's is 0."""
    values = results["dagger_by_state"][state][mode]
    cloning = [s[state][mode]["route_completion_per_episode"] for s in results["per_seed"]]
    out = []
    for r in range(results["dagger_rounds"] + 1):
        n = scored_episodes(results, r)
        after = values[f"route_completion_round_{r}_per_seed"]
        out.append(float(np.mean([a - np.mean(c[:n]) for a, c in zip(after, cloning, strict=True)])))
    return out


def _subset_sentence(results: dict[str, Any]) -> list[str]:
    """Where the rounds between cloning and the last drove only some of the episodes, say how many."""
    last, episodes = results["dagger_rounds"], results["episodes"]
    if last < 2 or (fewer := scored_episodes(results, 1)) >= episodes:
        return []
    middle = "Round 1 is" if last == 2 else f"Rounds 1 to {last - 1} are"
    return [
        f"{middle} scored on the first {fewer} of the {episodes} held-out episodes (a cheaper curve: their",
        f"route completion is of those episodes, their gain against cloning's on the same {fewer}); rounds 0",
        f"and {last} on all {episodes}.",
    ]


def rl_lines(results: dict[str, Any], out: Path, figures: Path) -> list[str]:
    """The RL rows: reward and route completion before (the imitation waypoint network) and after RL,
    early against late fusion paired on the same episodes, and each cell's reward curve (seed 0)."""
    by_state = results.get("rl_by_state", {})
    default = results.get("default_state")
    cells = [(state, mode, values) for state, modes in by_state.items() for mode, values in modes.items()
             if mode != "none" or state == default]  # fmt: skip
    if not cells:
        return []
    lines = [
        "## Reinforcement learning on the frozen KARNet",
        "",
        "The waypoint network's behaviour-cloned start (before) and the RL agent (after: its actor first",
        "distilled from that network, the critic warmed up, then TD3 or DDPG on the paper's reward), on the",
        "table's episodes; mean over seeds, 95 % intervals over seeds and episodes.",
        *_rl_agent(results["drive_experiment"].get("rl")),
        "",
        "| KARNet | reward before | reward after | 95 % | route completion before | after | 95 % | infractions/km |",
        "|---|---:|---:|---|---:|---:|---|---:|",
    ]
    for state, mode, v in cells:
        label = MODES[mode] + ("" if mode == "none" else f" ({state})")
        lines.append(
            f"| {label} | {_number(v, 'reward_before', 1, False)} | {_number(v, 'reward', 1, False)} | "
            f"{_interval(v, 'reward', 1)} | {_number(v, 'route_completion_before', 3, False)} | "
            f"{_number(v, 'route_completion', 3, False)} | {_interval(v, 'route_completion', 3)} | "
            f"{_number(v, 'infractions_per_km', 2, False)} |"
        )
    lines += ["", *_rl_gains(cells), *_rl_order(results), ""]
    curves = {}
    for state, mode, _ in cells:
        name = "none" if mode == "none" else f"{mode}-{state}"
        monitor = out / "runs" / "seed-0" / f"rl-{name}" / "monitor.csv"
        if monitor.is_file():
            curves[name] = _episode_rewards(monitor)
    if curves:
        reward_curves(curves, figures / "rl.png")
        lines += [f"![RL reward curves]({FIGURES}/rl.png)", ""]
    return lines


def _rl_agent(rl: dict[str, Any] | None) -> list[str]:
    """The agent's settings in words (`karnet train rl`'s flags)."""
    if not rl:
        return []
    what = "the whole action" if rl["residual"] == 0 else (
        f"a correction of the start's {'target speed' if rl['residual_on'] == 'speed' else 'action'} "
        f"of at most {rl['residual']} action units (`--residual`)"
    )  # fmt: skip
    return [
        f"Agent: {rl['algo'].upper()}, {rl['steps']} steps on {rl['envs']} env(s), the critic alone for the first "
        f"{rl['critic_warmup']}, acting on {what}; the critic learns from {rl['n_steps']}-step returns of the "
        f"reward x {rl['reward_scale']} (the reported reward is the paper's), exploration noise {rl['noise_sigma']}."
    ]


def _rl_gains(cells: list[tuple[str, str, dict[str, Any]]]) -> list[str]:
    """After RL − before, paired on the same episodes: route completion (issue 23 asks + 0.10) and reward."""
    out = []
    for state, mode, v in cells:
        if "minus_before" in v:  # results.json of runs before it was recorded lack it
            label = MODES[mode] + ("" if mode == "none" else f" ({state})")
            out.append(f"- {label}: {difference_sentence('after', 'before', v['minus_before'])} in route "
                       f"completion, {difference_sentence('after', 'before', v['reward_minus_before'])} in reward")  # fmt: skip
    return out


def _rl_order(results: dict[str, Any]) -> list[str]:
    """Early − late reward after RL, paired on the same episodes, per state form (the paper: 6324 vs 715.2)."""
    out = []
    for state, modes in results.get("rl_by_state", {}).items():
        if {"early", "late"} <= set(modes):
            rewards = {m: [[{"reward": r} for r in seed[state][m]["rl"]["episode_rewards"]] for seed in results["per_seed"]]
                       for m in ("early", "late")}  # fmt: skip
            diff = paired_completion_difference(rewards["early"], rewards["late"], key="reward")
            out.append(f"- {state}: {difference_sentence('early', 'late', diff)} in reward after RL "
                       "(the paper: 6324 early against 715.2 late)")  # fmt: skip
    return out


def _episode_rewards(monitor: Path) -> tuple[list[int], list[float]]:
    """(cumulative steps, reward) of each training episode in an SB3 monitor.csv."""
    with monitor.open() as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    lengths = np.cumsum([int(r["l"]) for r in rows])
    return [int(n) for n in lengths], [float(r["r"]) for r in rows]


def _paths_lines(out: Path) -> list[str]:
    if not (out / FIGURES / PATHS_PICTURE).is_file():
        return []
    return [
        "## Where each policy drove (seed 0)",
        "",
        "Each evaluation episode's path on the track from the hand-over (a dot), a red cross where it",
        "crashed or left the road; the same episodes in every panel.",
        "",
        f"![paths]({FIGURES}/{PATHS_PICTURE})",
        "",
    ]


def _pictures(out: Path, figures: Path) -> list[str]:
    """Seed 0's waypoints.png of every cell: predicted against true waypoints of validation windows."""
    runs = out / "runs" / "seed-0"
    found = sorted(p for p in runs.glob("waypoints-*") if (p / WAYPOINTS_PICTURE).is_file())
    lines = []
    for run in found:
        shutil.copyfile(run / WAYPOINTS_PICTURE, figures / f"{run.name}.png")
        lines.append(f"![{run.name}]({FIGURES}/{run.name}.png)")
    return lines


def write_drive_report(results: dict[str, Any], out: Path) -> Path:
    """Write OUT/results.json, OUT/report.md and OUT/figures/*.png; return the report's path."""
    figures = out / FIGURES
    figures.mkdir(parents=True, exist_ok=True)
    table = drive_table(results)
    results[TABLE] = "\n".join(table)
    (out / "results.json").write_text(canonical_json(results))
    data, ekf = results["dataset"], results["dataset"]["ekf"]
    config = results["drive_experiment"]
    wall = results.get("wall_time_s")
    lines = [
        "# karnet reproduce --drive: does the world model drive, and does the EKF state help it?",
        "",
        f"Profile `{results.get('profile', 'custom')}`, {results['seeds']} seed(s): model initialisation and data",
        f"order vary, the data and the episodes do not. {results['episodes']} closed-loop episodes per policy on",
        f"{results.get('env', 'highway-env')}, the same ones for every row (episode seed {config['episode_seed']}),",
        "each starting at a random point of the track; no evaluation episode is a training episode (their seeds",
        f"are disjoint: {len(results.get('eval_seeds', []))} evaluation against {len(results.get('train_seeds', []))} "
        "training seeds, both listed in `results.json`).",
        "KARNet rows: the mean over episodes, then the mean ± standard deviation of that over seeds (each",
        "seed's and each episode's value is in `results.json`); the 95 % intervals resample seeds and episodes",
        "(bootstrap). The reference rows are trained on nothing and driven once. A KARNet without EKF state",
        "reads no state, so one run serves both forms. An infraction is a collision or leaving the road.",
        "",
        *table,
        "",
        "Route completion: distance driven / route length until a collision, leaving the road or the",
        "time limit. Waypoint val L1: the waypoint network's best validation loss (L1 on the waypoints, m,",
        "plus L1 on the speed ahead, m/s).",
        "",
        *([f"Wall time: {wall} s on `{results['device']}`.", ""] if wall is not None else []),
        *dagger_lines(results, figures),
        *rl_lines(results, out, figures),
        *_paths_lines(out),
        "## The data",
        "",
        *data_lines(data, ekf),
        "",
        "## Waypoints on validation windows (seed 0)",
        "",
        *_pictures(out, figures),
        "",
        *rerun_lines(
            "The full recipe (dataset, training and driving settings) is in `results.json` under",
            "`drive_experiment`, `drive` and `dataset.recipe`",
            results["versions"],
        ),
    ]
    report = out / "report.md"
    report.write_text("\n".join(lines))
    return report
