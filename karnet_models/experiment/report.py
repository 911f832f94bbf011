"""The report of `karnet reproduce`: OUT/results.json, OUT/report.md and the pictures it links.

Every picture lives in OUT/figures/, and report.md links them by relative path, so the folder can be
moved or shared whole. The headline is test balanced accuracy (the classes are far from balanced), with
macro F1 and accuracy beside it and the majority class as the floor.
"""

from __future__ import annotations

import csv
import shutil
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from karnet_data.config import canonical_json
from karnet_data.format.schema import SPLITS
from karnet_data.stages.actions import class_table
from karnet_models.plots import confusion, learning_curves
from karnet_models.world_model import BASELINES

FIGURES = "figures"
MODES = {"none": "no EKF state", "late": "late fusion", "early": "early fusion"}
BASELINE_ROWS = {
    "ekf_only_ego": "EKF states alone (ego)",
    "ekf_only_paper": "EKF states alone (paper)",
    "latent_only": "autoencoder latent l_t alone",
    "majority_class": "majority class of the train split",
    "previous_action": "repeat the previous frame's action (learning-free)",
    "state_rule": "the action the vehicle-frame state implies (learning-free rule)",
}
METRICS = ("balanced_accuracy", "macro_f1", "accuracy")


def _pct(values: dict[str, Any], key: str) -> str:
    return f"{100 * values[f'{key}_mean']:.1f} ± {100 * values[f'{key}_std']:.1f}"


def _rows(results: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    """(short name, label, scores) of every model, the default state form first."""
    states = [
        results["default_state"],
        *(s for s in results["fusion_by_state"] if s != results["default_state"]),
    ]
    rows = []
    for state in states:
        for mode, values in results["fusion_by_state"][state].items():
            if mode == "none" and state != results["default_state"]:
                continue  # reads no state: the same run as in the default form
            label = f"KARNet, {MODES[mode]}" + ("" if mode == "none" else f" ({state})")
            rows.append((f"{mode}" if mode == "none" else f"{mode}-{state}", label, values))
    for name, values in results["baselines"].items():
        rows.append((name, f"baseline: {BASELINE_ROWS.get(name, name)}", values))
    return rows


def _bar_chart(results: dict[str, Any], path: Path) -> None:
    rows = _rows(results)
    fig = Figure(figsize=(9, 4), layout="constrained")
    ax = fig.add_subplot()
    x = np.arange(len(rows))
    for i, key in enumerate(METRICS):
        means = [100 * v[f"{key}_mean"] for _, _, v in rows]
        stds = [100 * v[f"{key}_std"] for _, _, v in rows]
        ax.bar(x + (i - 1) * 0.27, means, 0.27, yerr=stds, capsize=3, label=key.replace("_", " "))
    ax.set_xticks(x, [name for name, _, _ in rows], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("test split, %")
    ax.set_title(f"mean ± std over {results['seeds']} seed(s)")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=100)


def _class_histogram(histogram: dict[str, list[int]], path: Path) -> None:
    labels = [str(row["label"]) for row in class_table()]
    fig = Figure(figsize=(7, 3.8), layout="constrained")
    ax = fig.add_subplot()
    x = np.arange(len(labels))
    for i, split in enumerate(SPLITS):
        ax.bar(x + (i - 1) * 0.27, histogram[split], 0.27, label=split)
    ax.set_xticks(x, labels, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("frames")
    ax.set_title("action classes per split")
    ax.legend()
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=100)


def _metrics(run: Path) -> list[dict[str, str]]:
    path = run / "metrics.csv"
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _points(rows: list[dict[str, str]], phase: str, key: str) -> list[tuple[int, float]]:
    return [(int(r["step"]), float(r[key])) for r in rows if r["phase"] == phase and r.get(key)]


def _learning_curves(out: Path, figures: Path) -> list[str]:
    """Three figures from seed 0's metrics.csv files: the autoencoder, the KARNets, the classifiers."""
    runs = out / "runs" / "seed-0"
    found = sorted(p for p in runs.iterdir() if (p / "metrics.csv").is_file()) if runs.is_dir() else []
    ae = _metrics(runs / "ae")
    groups = {
        "curves-ae.png": ({"train": _points(ae, "train", "loss"), "val": _points(ae, "val", "loss")}, "loss"),
        "curves-karnet.png": (
            {p.name: _points(_metrics(p), "val", "loss") for p in found if p.name.startswith("karnet-")},
            "validation loss",
        ),
        "curves-classifiers.png": (
            {
                p.name: _points(_metrics(p), "val", "balanced_accuracy")
                for p in found
                if p.name.startswith("classifier-")
            },
            "validation balanced accuracy",
        ),
    }
    lines = []
    for file, (series, ylabel) in groups.items():
        stage = file.removeprefix("curves-").removesuffix(".png")
        learning_curves(series, figures / file, title=f"{stage}: learning curves (seed 0)", ylabel=ylabel)
        lines.append(f"![learning curves {stage}]({FIGURES}/{file})")
    for run in found:  # the per-run pictures: loss (and balanced accuracy), predicted frames
        for picture in ("loss.png", "frames.png"):
            if (run / picture).is_file():
                shutil.copyfile(run / picture, figures / f"{run.name}-{picture}")
                lines.append(f"![{run.name} {picture}]({FIGURES}/{run.name}-{picture})")
    return lines


def _table(results: dict[str, Any]) -> list[str]:
    lines = [
        "| model | balanced accuracy % | macro F1 % | accuracy % | next-frame MS-SSIM |",
        "|---|---:|---:|---:|---:|",
    ]
    for _, label, values in _rows(results):
        msssim = (
            f"{values['msssim_mean']:.3f} ± {values['msssim_std']:.3f}" if "msssim_mean" in values else ""
        )
        scores = " | ".join(_pct(values, m) for m in METRICS)
        lines.append(f"| {label} | {scores} | {msssim} |")
    return lines


def _quality(results: dict[str, Any]) -> list[str]:
    ae = results["autoencoder"]
    return [
        "## The world model against what needs no learning (test split, MS-SSIM)",
        "",
        "| frames | MS-SSIM |",
        "|---|---:|",
        f"| autoencoder reconstruction | {ae['msssim_mean']:.3f} ± {ae['msssim_std']:.3f} |",
        f"| the mean train frame | {results['mean_frame_msssim']:.3f} |",
        *(
            f"| KARNet next frame, {name} | {v['msssim_mean']:.3f} ± {v['msssim_std']:.3f} |"
            for name, _, v in _rows(results)
            if "msssim_mean" in v
        ),
        f"| copy the last frame | {results['copy_last_msssim']:.3f} |",
        "",
    ]


def _differences(
    results: dict[str, Any], title: str = "## Paired differences (test balanced accuracy)"
) -> list[str]:
    lines = [
        title,
        "",
        "Mean over seeds of the difference between two models scored on the same test windows; 95 % interval",
        "from a bootstrap over seeds and blocks of consecutive test windows (fixed generator seed). An interval",
        "that holds 0 is a tie. `ekf_only` is the EKF-states-alone baseline of the same state form;",
        "`previous_action` and `state_rule` the learning-free answers: a positive difference is a model's gain",
        "over them.",
        "",
        "| state | difference | estimate | 95 % interval |",
        "|---|---|---:|---|",
    ]
    for state, comparison in results["comparison"].items():
        for pair, d in comparison["differences"].items():
            a, b = pair.split("-", 1)
            lines.append(
                f"| {state} | {a} − {b} | {d['difference']:+.3f} | [{d['low']:+.3f}, {d['high']:+.3f}] |"
            )
    return [*lines, ""]


def _horizons(results: dict[str, Any]) -> list[str]:
    """A table and the paired differences of every label horizon after the first."""
    lines: list[str] = []
    for key, horizon in list(results.get("label_ahead", {}).items())[1:]:
        scores = {**horizon, "default_state": results["default_state"]}
        lines += [
            f"## Predicting the action {key} s ahead",
            "",
            f"The same world models; the classifiers (and the baselines) predict the action {key} s after each",
            f"window's last frame instead of at it ({horizon['test_windows']} test windows).",
            "",
            *_table(scores),
            "",
            *_differences(scores, f"### Paired differences, the action {key} s ahead"),
        ]
    return lines


WORLD_BASELINES = {
    "copy_last": "copy the last frame",
    "latent_copy": "the last frame's own reconstruction (the latent copied)",
    "ae_ceiling": "the target's own reconstruction (the autoencoder's ceiling)",
    "ego_warp": "the last frame moved by the EKF's motion (physics only)",
}


def _world_model(results: dict[str, Any], out: Path, figures: Path) -> list[str]:
    """The world model at horizons: a table of MS-SSIM per series, the paired differences, pictures."""
    world = results.get("world_model") or {}
    if not world:
        return []
    horizons, seconds = world["horizons"], world["horizons_s"]
    head = " | ".join(f"{h} ({s:.2f} s)" for h, s in zip(horizons, seconds, strict=True))
    lines = [
        "## The world model at horizons (test split, MS-SSIM, open loop)",
        "",
        "Each KARNet reads 4 frames, then feeds its own predictions back and is scored on the frames that many",
        f"steps ahead ({world['windows']} test windows spread over the split; mean ± std over seeds).",
        "",
        f"| series | {head} |",
        "|---|" + "---:|" * len(horizons),
    ]

    def row(label: str, values: dict[str, Any]) -> str:
        cells = [
            f"{values[f'horizon_{h}']['msssim_mean']:.3f} ± {values[f'horizon_{h}']['msssim_std']:.3f}"
            for h in horizons
        ]
        return f"| {label} | {' | '.join(cells)} |"

    models = sorted(
        (
            k
            for k in world
            if k
            not in (
                "horizons",
                "horizons_s",
                "windows",
                "baselines",
                "comparison",
                "compared_horizon",
                "detail",
            )
        ),
        key=_mode_key,
    )
    lines += [row(f"KARNet {name}", world[name]) for name in models]
    detail = world.get("detail") or {}
    lines += [row(f"KARNet {name} + last frame's detail", detail[name]) for name in models if name in detail]
    lines += [
        row(f"baseline: {WORLD_BASELINES.get(b, b)}", world["baselines"][b])
        for b in sorted(world["baselines"], key=_baseline_key)
    ]
    if detail:
        lines += ["", *_detail_lines(detail)]
    at = world["compared_horizon"]
    lines += [
        "",
        f"### Paired differences at {at} frames (MS-SSIM; 95 % bootstrap over seeds and windows)",
        "",
        "| state | difference | estimate | 95 % interval |",
        "|---|---|---:|---|",
    ]
    for state, pairs in world["comparison"].items():
        for pair, d in sorted(pairs.items(), key=lambda item: _pair_key(item[0])):
            a, b = pair.split(" vs ")
            lines.append(
                f"| {state} | {a} − {b} | {d['difference']:+.3f} | [{d['low']:+.3f}, {d['high']:+.3f}] |"
            )
    runs = out / "runs" / "seed-0"
    for run in sorted(runs.glob("karnet-*")) if runs.is_dir() else []:
        if (run / "world-model.png").is_file():
            shutil.copyfile(run / "world-model.png", figures / f"{run.name}-world-model.png")
            lines.append(f"![{run.name} at horizons]({FIGURES}/{run.name}-world-model.png)")
    return [*lines, ""]


# The world model's rows in the order a run writes them (results.json's keys are sorted): no state, then
# per state form late and early, the paper's absolute form last; the pairs as reproduce makes them.
def _mode_key(name: str) -> tuple[int, int, int]:
    fusion, _, state = name.partition("-")
    if name == "none":
        return (0, 0, 0)
    if fusion not in ("late", "early"):  # none-absolute
        return (2, 0, 0)
    return (
        1,
        ("ego", "paper").index(state) if state in ("ego", "paper") else 2,
        ("late", "early").index(fusion),
    )


def _baseline_key(name: str) -> int:
    return BASELINES.index(name) if name in BASELINES else len(BASELINES)


def _pair_key(pair: str) -> tuple[int, tuple[int, int, int], int]:
    """Fused modes against no state, early against late, each model against the easy answers, none
    against the paper's absolute form."""
    a, _, b = pair.partition(" vs ")
    if b == "none":
        return (0, _mode_key(a), 0)
    if a.startswith("early") and b.startswith("late"):
        return (1, _mode_key(a), 0)
    if b in BASELINES:
        return (2, _mode_key(a), _baseline_key(b))
    return (3, _mode_key(a), 0)


def _detail_lines(detail: dict[str, Any]) -> list[str]:
    """What "+ last frame's detail" is, and its paired differences at 1 frame and the compared horizon."""
    lines = [
        "\"+ last frame's detail\": the decoded prediction plus w × (the last context frame − the model's own",
        "reconstruction of it), the texture the autoencoder's bottleneck drops; w per horizon (0, 0.25, …, 1)",
        f"fitted on the {detail['fit_split']} split of each seed, scored here on the test split.",
        "",
        "| horizon | difference | estimate | 95 % interval |",
        "|---|---|---:|---|",
    ]
    for horizon, pairs in sorted(detail["comparison"].items(), key=lambda item: int(item[0].split("_")[1])):
        for pair, d in sorted(pairs.items(), key=lambda item: _pair_key(item[0])):
            a, b = pair.split(" vs ")
            lines.append(
                f"| {horizon.removeprefix('horizon_')} | {a} + detail − {WORLD_BASELINES.get(b, b)} | "
                f"{d['difference']:+.3f} | [{d['low']:+.3f}, {d['high']:+.3f}] |"
            )
    return lines


def _signed(value: float) -> str:
    return f"{value:+.3f}".replace("-", "−")


def _waypoints(results: dict[str, Any]) -> list[str]:
    """The waypoint heads' L1 (m + m/s, lower is better) per state form, and whether each fused head is at
    most its parts."""
    found = results.get("waypoints") or {}
    states = [k for k in found if isinstance(found[k], dict) and "sentence" in found[k]]
    if not states:
        return []
    lines = [
        "## Waypoint heads: validation and test L1 (m + m/s, lower is better)",
        "",
        f"The waypoint network (the drive table's head) on each KARNet and on the window's EKF states alone; a "
        f"fused head's state branch starts as the states-alone run. Test L1 over {found['test_windows']} "
        f"windows; the pairs resample seeds and blocks of {results['experiment']['bootstrap_block']} "
        "consecutive windows (95 % intervals).",
        "",
        "| state | head | validation L1 | test L1 |",
        "|---|---|---:|---:|",
    ]
    for state in states:
        for name, values in found[state].items():
            if isinstance(values, dict) and "test_l1_mean" in values:
                val = f"{values['val_l1_mean']:.3f} ± {values['val_l1_std']:.3f}"
                lines.append(
                    f"| {state} | {name} | {val} | {values['test_l1_mean']:.3f} ± {values['test_l1_std']:.3f} |"
                )
    lines.append("")
    for state in states:
        pairs = found[state]["differences"]
        said = "; ".join(
            f"{k.replace(' vs ', ' − ')} {_signed(v['difference'])} [{_signed(v['low'])}, {_signed(v['high'])}]"
            for k, v in pairs.items()
        )
        lines += [f"- {found[state]['sentence']} {said}.", ""]
    return lines


def _confusions(figures: Path, results: dict[str, Any]) -> list[str]:
    lines = ["## Confusion matrices (test split, summed over seeds)", ""]
    labels = [str(row["label"]) for row in class_table()]
    for name, _, values in _rows(results):
        if "confusion_matrix_sum" not in values:
            continue
        file = f"confusion-{name}.png"
        matrix = np.asarray(values["confusion_matrix_sum"], dtype=np.int64)
        confusion(matrix, labels, figures / file, title=f"{name}: test split, all seeds")
        lines.append(f"![confusion {name}]({FIGURES}/{file})")
    return lines


def write_report(results: dict[str, Any], out: Path) -> Path:
    """Write OUT/results.json, OUT/report.md and OUT/figures/*.png; return the report's path."""
    figures = out / FIGURES
    figures.mkdir(parents=True, exist_ok=True)
    _bar_chart(results, figures / "scores.png")
    _class_histogram(results["dataset"]["class_histogram"], figures / "classes.png")
    (out / "results.json").write_text(canonical_json(results))
    data, ekf = results["dataset"], results["dataset"]["ekf"]
    profile = results.get("profile", "custom")
    lines = [
        "# karnet reproduce: does the EKF state help KARNet, and where?",
        "",
        *(f"- {c['sentence']}" for c in results["comparison"].values()),
        *(f"- {c['parts']['sentence']}" for c in results["comparison"].values() if "parts" in c),
        *(f"- {w['sentence']}" for w in (results.get("waypoints") or {}).values() if isinstance(w, dict)),
        "",
        f"Profile `{profile}`: test split of one highway-env dataset, {results['seeds']} seed(s) (model",
        "initialisation and data order vary, the data do not). Every figure is the mean ± standard deviation",
        f"over seeds (each seed's is in `results.json`). `fusion` in results.json is the `{results['default_state']}`",
        "state form, the one that carries the signal: the paper's world-frame [p, v] depends on where a drive",
        "starts and which way it heads, which does not generalise across drives. KARNet without EKF state reads",
        "no state, so one run serves both forms.",
        "",
        *_table(results),
        "",
        f"![scores]({FIGURES}/scores.png)",
        "",
        *_differences(results),
        *_horizons(results),
        *_quality(results),
        *_world_model(results, out, figures),
        *_waypoints(results),
        "## The data",
        "",
        *data_lines(data, ekf),
        "",
        f"![classes]({FIGURES}/classes.png)",
        "",
        "## Learning curves (seed 0)",
        "",
        *_learning_curves(out, figures),
        "",
        *_confusions(figures, results),
        "",
        *rerun_lines(
            "The full recipe (dataset and training settings) is in `results.json` under `experiment` and",
            "`dataset.recipe`",
            results["versions"],
        ),
    ]
    report = out / "report.md"
    report.write_text("\n".join(lines))
    return report


def rerun_lines(recipe: str, keys: str, versions: dict[str, str]) -> list[str]:
    """The "To rerun" section of every report: where results.json holds the recipe, and the versions."""
    listed = ", ".join(f"{k} {v}" for k, v in sorted(versions.items()))
    return ["## To rerun", "", recipe, f"{keys}; software versions: {listed}.", ""]


def data_lines(data: dict[str, Any], ekf: dict[str, Any]) -> list[str]:
    """The dataset's ids, size, splits and EKF error: the "The data" lines of every report."""
    return [
        f"- dataset version id `{data['version_id']}`, recipe id `{data['recipe_id']}`, {data['frames']} frames",
        "- splits: " + ", ".join(f"{s} {data['splits'][s]['frames']} frames" for s in SPLITS),
        f"- EKF against the simulator's truth: position RMSE {ekf['position_rmse_m']:.3f} m, "
        f"speed RMSE {ekf['speed_rmse_mps']:.3f} m/s",
    ]
