"""PNG pictures of a run: loss curves, frame strips, a confusion matrix; and learning curves of several.

matplotlib's object API (Figure + Agg canvas), never pyplot: no global backend, no windows, safe in
worker processes and tests.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def _save(fig: Figure, path: Path) -> None:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=100)


def _column(rows: Sequence[Mapping[str, str]], phase: str, key: str) -> list[tuple[int, float]]:
    return [(int(r["step"]), float(r[key])) for r in rows if r["phase"] == phase and r.get(key)]


def loss_curves(rows: Sequence[dict[str, str]], path: Path, *, title: str) -> None:
    """Training loss per step (and its running mean) and validation loss per evaluation; for a classifier
    also its validation balanced accuracy (right axis), the score best.pt is chosen by."""
    fig = Figure(figsize=(7, 4), layout="constrained")
    ax = fig.add_subplot()
    for phase, style in (("train", "-"), ("val", "o-")):
        points = [(int(r["step"]), float(r["loss"])) for r in rows if r["phase"] == phase and r["loss"]]
        if not points:
            continue
        steps, losses = np.array(points).T
        ax.plot(steps, losses, style, alpha=0.4 if phase == "train" else 1.0, label=phase)
        if phase == "train" and len(losses) >= 20:
            k = max(len(losses) // 20, 2)
            smooth = np.convolve(losses, np.ones(k) / k, mode="valid")
            ax.plot(steps[k - 1 :], smooth, "-", label=f"train (mean of {k})")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(loc="upper left")
    scores = _column(rows, "val", "balanced_accuracy")
    if scores:
        right = ax.twinx()
        steps, values = np.array(scores).T
        right.plot(steps, values, "s-", color="tab:purple", label="val balanced accuracy")
        right.set_ylim(0.0, 1.0)
        right.set_ylabel("balanced accuracy")
        right.legend(loc="upper right")
    _save(fig, path)


def learning_curves(
    series: Mapping[str, Sequence[tuple[int, float]]], path: Path, *, title: str, ylabel: str
) -> None:
    """One line per run: (step, value) points, e.g. the validation loss or balanced accuracy of each."""
    fig = Figure(figsize=(7, 4), layout="constrained")
    ax = fig.add_subplot()
    for label, points in series.items():
        if points:
            steps, values = np.array(points).T
            ax.plot(steps, values, ".-", label=label)
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=7)
    _save(fig, path)


def frame_strip(rows: Sequence[tuple[str, npt.NDArray[np.floating]]], path: Path, *, title: str) -> None:
    """One row of grayscale frames per (label, (N, H, W) array in [0, 1])."""
    columns = max(len(frames) for _, frames in rows)
    fig = Figure(figsize=(1.6 * columns, 1.7 * len(rows)), layout="constrained")
    axes = fig.subplots(len(rows), columns, squeeze=False)
    for r, (label, frames) in enumerate(rows):
        for c in range(columns):
            ax = axes[r][c]
            ax.set_xticks([])
            ax.set_yticks([])
            if c < len(frames):
                ax.imshow(frames[c], cmap="gray", vmin=0.0, vmax=1.0)
            else:
                ax.set_axis_off()
        axes[r][0].set_ylabel(label)
    fig.suptitle(title)
    _save(fig, path)


def confusion(matrix: npt.NDArray[np.int64], labels: Sequence[str], path: Path, *, title: str) -> None:
    """Counts with row-normalised colour (rows: true class, columns: predicted)."""
    totals = matrix.sum(axis=1, keepdims=True)
    share = np.divide(matrix, totals, out=np.zeros(matrix.shape), where=totals > 0)
    fig = Figure(figsize=(7.5, 6.5), layout="constrained")
    ax = fig.add_subplot()
    image = ax.imshow(share, cmap="Blues", vmin=0.0, vmax=1.0)
    for i in range(matrix.shape[0]):
        for j in range(matrix.shape[1]):
            ax.text(
                j,
                i,
                str(matrix[i, j]),
                ha="center",
                va="center",
                color="white" if share[i, j] > 0.5 else "black",
                fontsize=8,
            )
    ax.set_xticks(range(len(labels)), labels, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(len(labels)), labels, fontsize=7)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title)
    fig.colorbar(image, ax=ax, label="share of the true class")
    _save(fig, path)


def dagger_curve(curves: Mapping[str, Sequence[float]], path: Path) -> None:
    """Route completion gained over behaviour cloning (on the same episodes) after each DAgger round
    (round 0: cloning itself, 0), one line per model."""
    fig = Figure(figsize=(6, 3.5), layout="constrained")
    ax = fig.add_subplot()
    for label, values in curves.items():
        ax.plot(range(len(values)), values, "o-", label=label)
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.set(xlabel="DAgger round (0: behaviour cloning)", ylabel="route completion − cloning's")
    ax.set_xticks(range(max((len(v) for v in curves.values()), default=1)))
    ax.grid(alpha=0.3)
    ax.legend()
    _save(fig, path)


def track_paths(
    borders: Sequence[npt.NDArray[np.floating]],
    panels: Mapping[str, Sequence[tuple[npt.NDArray[np.floating], bool]]],
    path: Path,
) -> None:
    """Small multiples, one per policy: the lane borders in grey, each episode's path (highway-env's x,
    y, y down), a red cross where an episode ended by a collision or leaving the road."""
    cols = min(len(panels), 4) or 1
    rows = -(-len(panels) // cols) or 1
    fig = Figure(figsize=(3.6 * cols, 2.0 * rows), layout="constrained")  # a loop track is about 2:1
    for i, (name, episodes) in enumerate(panels.items()):
        ax = fig.add_subplot(rows, cols, i + 1)
        for line in borders:
            ax.plot(line[:, 0], line[:, 1], color="0.8", lw=0.6)
        for points, failed in episodes:
            if len(points) == 0:
                continue
            ax.plot(points[:, 0], points[:, 1], lw=1.2, alpha=0.8)
            ax.plot(*points[0], "o", color="green", ms=3)
            if failed:
                ax.plot(*points[-1], "x", color="red", ms=6, mew=2)
        ax.set_title(name, fontsize=9)
        ax.set_aspect("equal")
        ax.invert_yaxis()  # highway-env's y points down: the picture matches its render
        ax.set_xticks([])
        ax.set_yticks([])
    _save(fig, path)


def reward_curves(curves: Mapping[str, tuple[Sequence[int], Sequence[float]]], path: Path) -> None:
    """Each training episode's reward against the environment steps so far, one line per model."""
    fig = Figure(figsize=(6, 3.5), layout="constrained")
    ax = fig.add_subplot()
    for label, (steps, rewards) in curves.items():
        ax.plot(steps, rewards, ".-", alpha=0.8, label=label)
    ax.set(xlabel="environment steps", ylabel="episode reward")
    ax.grid(alpha=0.3)
    ax.legend()
    _save(fig, path)
