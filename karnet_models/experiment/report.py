"""The report of `karnet reproduce`: OUT/results.json, OUT/report.md and the pictures it links.

Every picture lives in OUT/figures/, and report.md links them by relative path, so the folder can be
moved or shared whole.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from karnet_data.config import canonical_json
from karnet_data.format.schema import SPLITS
from karnet_data.stages.actions import class_table
from karnet_models.plots import confusion

FIGURES = "figures"
ROWS = {"none": "KARNet, no EKF state", "late": "KARNet, late fusion", "early": "KARNet, early fusion"}
BASELINE_ROWS = {"ekf_only": "EKF states alone", "latent_only": "autoencoder latent l_t alone"}


def _pct(values: dict[str, Any], key: str) -> str:
    return f"{100 * values[f'{key}_mean']:.1f} ± {100 * values[f'{key}_std']:.1f}"


def _bar_chart(results: dict[str, Any], path: Path) -> None:
    names = [*results["fusion"], *results["baselines"]]
    groups = [*results["fusion"].values(), *results["baselines"].values()]
    fig = Figure(figsize=(7, 3.8), layout="constrained")
    ax = fig.add_subplot()
    x = np.arange(len(names))
    for i, key in enumerate(("accuracy", "balanced_accuracy", "macro_f1")):
        means = [100 * g[f"{key}_mean"] for g in groups]
        stds = [100 * g[f"{key}_std"] for g in groups]
        ax.bar(x + (i - 1) * 0.27, means, 0.27, yerr=stds, capsize=3, label=key.replace("_", " "))
    ax.set_xticks(x, names)
    ax.set_ylabel("test split, %")
    ax.set_title(f"mean ± std over {results['seeds']} seeds")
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


def _copy_run_pictures(out: Path, figures: Path) -> list[tuple[str, str]]:
    """Loss curves and frame strips of seed 0's runs, copied next to the report."""
    copied = []
    runs = out / "runs" / "seed-0"
    for run in ["ae", *(f"karnet-{m}" for m in ROWS), *(f"classifier-{m}" for m in ROWS)]:
        for picture in ("loss.png", "frames.png"):
            source = runs / run / picture
            if source.is_file():
                name = f"{run}-{picture}"
                shutil.copyfile(source, figures / name)
                copied.append((run, name))
    return copied


def _table(results: dict[str, Any]) -> list[str]:
    lines = [
        "| model | accuracy % | balanced accuracy % | macro F1 % | next-frame MS-SSIM |",
        "|---|---:|---:|---:|---:|",
    ]
    for mode, values in results["fusion"].items():
        msssim = f"{values['msssim_mean']:.3f} ± {values['msssim_std']:.3f}"
        lines.append(
            f"| {ROWS[mode]} | {_pct(values, 'accuracy')} | {_pct(values, 'balanced_accuracy')} "
            f"| {_pct(values, 'macro_f1')} | {msssim} |"
        )
    for name, values in results["baselines"].items():
        lines.append(
            f"| baseline: {BASELINE_ROWS[name]} | {_pct(values, 'accuracy')} "
            f"| {_pct(values, 'balanced_accuracy')} | {_pct(values, 'macro_f1')} | |"
        )
    return lines


def _figure_lines(figures: Path, results: dict[str, Any], copied: list[tuple[str, str]]) -> list[str]:
    lines = ["## Confusion matrices (test split, summed over seeds)", ""]
    labels = [str(row["label"]) for row in class_table()]
    groups = {**{f"karnet-{m}": v for m, v in results["fusion"].items()}, **results["baselines"]}
    for name, values in groups.items():
        file = f"confusion-{name}.png"
        matrix = np.asarray(values["confusion_matrix_sum"], dtype=np.int64)
        confusion(matrix, labels, figures / file, title=f"{name}: test split, all seeds")
        lines.append(f"![confusion {name}]({FIGURES}/{file})")
    lines += ["", "## Loss curves and predicted frames (seed 0)", ""]
    for run, file in copied:
        lines.append(f"![{run}]({FIGURES}/{file})")
    return lines


def write_report(results: dict[str, Any], out: Path) -> Path:
    """Write OUT/results.json, OUT/report.md and OUT/figures/*.png; return the report's path."""
    figures = out / FIGURES
    figures.mkdir(parents=True, exist_ok=True)
    _bar_chart(results, figures / "scores.png")
    _class_histogram(results["dataset"]["class_histogram"], figures / "classes.png")
    copied = _copy_run_pictures(out, figures)
    (out / "results.json").write_text(canonical_json(results))
    data, ekf = results["dataset"], results["dataset"]["ekf"]
    lines = [
        "# karnet reproduce: does the EKF state help KARNet, and where?",
        "",
        results["conclusion"]["sentence"],
        "",
        f"Test split of one highway-env dataset, {results['seeds']} seeds (model initialisation and data",
        "order vary, the data does not). Every figure is the mean ± standard deviation over seeds; each",
        "seed's figure is in `results.json`.",
        "",
        *_table(results),
        "",
        f"![scores]({FIGURES}/scores.png)",
        "",
        "## The data",
        "",
        f"- dataset version id `{data['version_id']}`, recipe id `{data['recipe_id']}`, {data['frames']} frames",
        "- splits: " + ", ".join(f"{s} {data['splits'][s]['frames']} frames" for s in SPLITS),
        f"- EKF against the simulator's truth: position RMSE {ekf['position_rmse_m']:.3f} m, "
        f"speed RMSE {ekf['speed_rmse_mps']:.3f} m/s",
        "",
        f"![classes]({FIGURES}/classes.png)",
        "",
        *_figure_lines(figures, results, copied),
        "",
        "## To rerun",
        "",
        "The full recipe (dataset and training settings) is in `results.json` under `experiment` and",
        "`dataset.recipe`; software versions: "
        + ", ".join(f"{k} {v}" for k, v in sorted(results["versions"].items()))
        + ".",
        "",
    ]
    report = out / "report.md"
    report.write_text("\n".join(lines))
    return report
