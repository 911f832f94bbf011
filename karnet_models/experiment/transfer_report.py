"""The report of `karnet reproduce --data`: the sim-to-real table, for people.

OUT/results.json (everything, `transfer.<scratch|pretrained>.<images|images_state>`), OUT/report.md (the
table beside the paper's, the easy answers, the paired differences with their intervals) and
OUT/figures/transfer.png.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from karnet_data.config import canonical_json
from karnet_data.format.schema import SPLITS
from karnet_models.experiment.report import BASELINE_ROWS, FIGURES, _pct, rerun_lines
from karnet_models.experiment.stats import difference_sentence, verdict
from karnet_models.experiment.transfer import EASY, INITS, INPUTS, LEARNT, PAIRS

INPUT_NAMES = {"images": "images only", "images_state": "images + IMU & GNSS (EKF state)"}
INIT_NAMES = {"scratch": "trained on the real data alone", "pretrained": "pretrained in the sim, fine-tuned"}
ROWS = {
    **BASELINE_ROWS,
    "ekf_only": "EKF state alone (classifier)",
    "latent_only": "latent of the autoencoder trained on the real data alone (classifier)",
}


def write_transfer_report(results: dict[str, Any], out: Path) -> Path:
    """Write OUT/results.json, OUT/report.md and OUT/figures/transfer.png; return the report's path."""
    figures = out / FIGURES
    figures.mkdir(parents=True, exist_ok=True)
    _chart(results, figures / "transfer.png")
    (out / "results.json").write_text(canonical_json(results))
    report = out / "report.md"
    report.write_text("\n".join(_lines(results)))
    return report


def sentences(results: dict[str, Any]) -> list[str]:
    """What pretraining and the state did, each with its 95 % interval (test balanced accuracy)."""
    return [_said(a, b, results["comparison"][f"{a}-{b}"]) for a, b in PAIRS]


def _said(a: str, b: str, interval: dict[str, float]) -> str:
    held = {">": "helped", "<": "hurt", "=": "made no difference that holds"}[verdict(interval)]
    what = "pretraining in the sim" if a.startswith("pretrained") and b.startswith("scratch") else "the state"
    where = a.split("/")[1] if what.startswith("pretraining") else a.split("/")[0]
    return f"{what.capitalize()} ({where}) {held}: {difference_sentence(a, b, interval)}."


def _table(results: dict[str, Any]) -> list[str]:
    paper = results["paper_accuracy"]
    lines = [
        "| KARNet | " + " | ".join(INPUT_NAMES[i] for i in INPUTS) + " |",
        "|---|" + "---|" * len(INPUTS),
    ]
    for init in INITS:
        cells = [results["transfer"][init][i] for i in INPUTS]
        lines.append(
            f"| {INIT_NAMES[init]} | "
            + " | ".join(f"{_pct(c, 'accuracy')} ({_pct(c, 'balanced_accuracy')} balanced)" for c in cells)
            + " |"
        )
    lines.append(
        "| the paper (Udacity, fine-tuned) | "
        + " | ".join(f"{paper[i]['mean']:.2f} ± {paper[i]['std']:.2f}" for i in INPUTS)
        + " |"
    )
    return lines


def _baselines(results: dict[str, Any]) -> list[str]:
    lines = ["| easy answer | accuracy % | balanced accuracy % |", "|---|---|---|"]
    for name, scores in results["baselines"].items():
        lines.append(
            f"| {ROWS.get(name, name)} | {_pct(scores, 'accuracy')} | {_pct(scores, 'balanced_accuracy')} |"
        )
    return lines


def _against_easy(results: dict[str, Any]) -> list[str]:
    lines = []
    for init in INITS:
        for input_ in INPUTS:
            cell = f"{init}/{input_}"
            said = [f"{easy} {verdict(results['comparison'][f'{cell}-{easy}'])}" for easy in (*EASY, *LEARNT)]
            lines.append(f"- {cell}: " + ", ".join(said).replace(" =", " tie"))
    return lines


def _chart(results: dict[str, Any], path: Path) -> None:
    names = [f"{init}/{i}" for init in INITS for i in INPUTS] + list(results["baselines"])
    scores = [
        results["transfer"][n.split("/")[0]][n.split("/")[1]] if "/" in n else results["baselines"][n]
        for n in names
    ]
    fig = Figure(figsize=(9, 4), layout="constrained")
    ax = fig.add_subplot()
    x = np.arange(len(names))
    for offset, key in ((-0.2, "accuracy"), (0.2, "balanced_accuracy")):
        means = [100 * s[f"{key}_mean"] for s in scores]
        stds = [100 * s[f"{key}_std"] for s in scores]
        ax.bar(x + offset, means, 0.4, yerr=stds, capsize=3, label=key.replace("_", " "))
    for i, init in enumerate(INPUTS):  # the paper's fine-tuned accuracy as a mark over its cell
        paper = results["paper_accuracy"][init]["mean"]
        ax.plot(
            [2 + i - 0.4, 2 + i + 0.4], [paper, paper], "k--", lw=1, label="the paper" if i == 0 else None
        )
    ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("test split, %")
    ax.set_title(f"real data, mean ± std over {results['seeds']} seed(s)")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=100)


def _data(name: str, data: dict[str, Any], windows: dict[str, Any]) -> str:
    splits = ", ".join(f"{s} {data['splits'][s]['frames']}" for s in SPLITS)
    return (
        f"- {name}: `{data['source']}`, version id `{data['version_id']}`, {data['episodes']} episodes, "
        f"{data['frames']} frames ({splits}) at {windows['fps']:g} fps; KARNet window "
        f"{windows['karnet_window']} frames, the last {windows['karnet_horizon']} predicted"
    )


def _lines(results: dict[str, Any]) -> list[str]:
    windows = results["windows"]
    return [
        "# karnet reproduce --data: from the simulator to real drives",
        "",
        *(f"- {s}" for s in sentences(results)),
        "",
        f"Profile `{results.get('profile', 'custom')}`, {results['seeds']} seed(s), {results['test_windows']} test "
        "windows of the real data. Accuracy, then balanced accuracy (the classes are far from balanced), mean ± std",
        "over seeds; the sim models are trained once and each seed fine-tunes them (and trains the scratch models)",
        "afresh. `images + IMU & GNSS` fuses the EKF state "
        f"({results['experiment']['fusion']}, `{results['experiment']['state']}` form).",
        "",
        *_table(results),
        "",
        f"![transfer]({FIGURES}/transfer.png)",
        "",
        "## The easy answers",
        "",
        *_baselines(results),
        "",
        "Each model against them (test balanced accuracy, 95 % paired bootstrap interval: `>` above, `<` below,"
        " tie):",
        "",
        *_against_easy(results),
        "",
        "## The data",
        "",
        _data("real", results["dataset"], windows["data"]),
        _data("sim (pretraining)", results["pretrain_dataset"], windows["pretrain_data"]),
        f"- classifier window {windows['data']['classifier_window']} frame(s) of the real data",
        "",
        *rerun_lines(
            "The settings are in `results.json` under `experiment`, the datasets' recipes under",
            "`dataset.recipe` and `pretrain_dataset.recipe`",
            results["versions"],
        ),
    ]
