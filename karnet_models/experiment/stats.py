"""Paired differences between two models' test balanced accuracy, with a bootstrap confidence interval.

Every model of the comparison is scored on the same test windows, once per seed, so the difference
between two modes is paired: d = mean over seeds of BA(a, seed) - BA(b, seed). Its 95 % interval comes
from resampling both sources of chance together, with a fixed generator seed so a rerun gives the same
interval: the seeds (with replacement) and the test windows, in blocks of consecutive windows (a window
shares T-1 frames and usually its action with the next, so resampling single windows would pretend to
more independent evidence than there is). With one seed the interval covers the test sample only.

`verdict` reads an interval: `>` or `<` when it excludes 0, a tie otherwise. `order_sentence` says per state
form whether the paper's order early > late > none held, with every difference and its interval.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from karnet_data.format.schema import NUM_CLASSES

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
ORDER = ("early", "late", "none")  # the paper's claim, best first
PAIRS = (("late", "none"), ("early", "late"), ("early", "none"))


def balanced_accuracies(true: IntArray, predicted: IntArray, num_classes: int = NUM_CLASSES) -> FloatArray:
    """(S,) balanced accuracy of each row of (S, N) predictions against (N,) true classes."""
    codes = true[None, :] * num_classes + predicted  # (S, N)
    offsets = np.arange(len(predicted))[:, None] * num_classes * num_classes
    counts = np.bincount((codes + offsets).ravel(), minlength=len(predicted) * num_classes**2)
    matrices = counts.reshape(len(predicted), num_classes, num_classes)
    support = matrices.sum(axis=2)  # (S, K): the same in every row
    present = support[0] > 0
    recall = np.diagonal(matrices, axis1=1, axis2=2)[:, present] / support[:, present]
    return np.asarray(recall.mean(axis=1), dtype=np.float64)


def _blocks(n: int, block: int) -> list[IntArray]:
    return [np.arange(start, min(start + block, n)) for start in range(0, n, block)]


def paired_differences(
    true: IntArray,
    predictions: Mapping[str, IntArray],
    pairs: Sequence[tuple[str, str]],
    *,
    resamples: int = 2000,
    block: int = 20,
    seed: int = 0,
) -> dict[str, dict[str, Any]]:
    """{"a-b": {"difference", "low", "high", "resamples"}} for each pair; predictions are (S, N) per model."""
    names = sorted({name for pair in pairs for name in pair})
    point = {name: balanced_accuracies(true, predictions[name]) for name in names}  # (S,) each
    seeds = len(predictions[names[0]])
    rng = np.random.default_rng(seed)
    blocks = _blocks(len(true), block)
    draws: dict[str, list[float]] = {f"{a}-{b}": [] for a, b in pairs}
    for _ in range(resamples):
        picked = np.concatenate([blocks[i] for i in rng.integers(0, len(blocks), len(blocks))])
        chosen = rng.integers(0, seeds, seeds)
        scores = {
            name: balanced_accuracies(true[picked], predictions[name][chosen][:, picked]) for name in names
        }
        for a, b in pairs:
            draws[f"{a}-{b}"].append(float(np.mean(scores[a] - scores[b])))
    out = {}
    for a, b in pairs:
        low, high = np.percentile(draws[f"{a}-{b}"], [2.5, 97.5])
        out[f"{a}-{b}"] = {
            "difference": float(np.mean(point[a] - point[b])),
            "low": float(low),
            "high": float(high),
            "resamples": resamples,
            "block_windows": block,
            "seeds": seeds,
        }
    return out


def verdict(interval: Mapping[str, float]) -> str:
    """'>' when the 95 % interval lies above 0, '<' below it, '=' (a tie) when it holds 0."""
    if interval["low"] > 0:
        return ">"
    if interval["high"] < 0:
        return "<"
    return "="


def _num(value: float) -> str:
    return f"{value:+.2f}".replace("-", "−")  # the minus sign, as in the difference's name


def _say(a: str, b: str, interval: Mapping[str, float]) -> str:
    tie = " (a tie)" if verdict(interval) == "=" else ""
    bounds = f"[{_num(interval['low'])}, {_num(interval['high'])}]"
    return f"{a} − {b} = {_num(interval['difference'])} {bounds}{tie}"


def order_sentence(state: str, differences: Mapping[str, Mapping[str, float]]) -> dict[str, Any]:
    """Whether early > late > none held for one state form (both steps with intervals above 0), and why."""
    steps = [("early", "late"), ("late", "none")]
    verdicts = {f"{a}-{b}": verdict(differences[f"{a}-{b}"]) for a, b in steps}
    held = all(v == ">" for v in verdicts.values())
    supported = []
    for a, b in (*steps, ("early", "none")):
        v = verdict(differences[f"{a}-{b}"])
        supported.append(f"{a} and {b} tie" if v == "=" else f"{a} {v} {b}")
    detail = ", ".join(_say(a, b, differences[f"{a}-{b}"]) for a, b in (steps[1], steps[0]))
    sentence = (
        f"State `{state}`: early > late > none {'held' if held else 'did not hold'}: {detail} "
        f"(test balanced accuracy, 95 % bootstrap interval). What the data support: {'; '.join(supported)}."
    )
    return {"order_early_late_none_held": held, "verdicts": verdicts, "sentence": sentence}


def parts_sentence(state: str, differences: Mapping[str, Mapping[str, float]]) -> dict[str, Any]:
    """Whether each fused mode scores at least its own parts, the EKF state alone and the images alone
    (KARNet none): below a part only where the difference's whole 95 % interval lies below 0."""
    below = {
        mode: [part for part in ("ekf_only", "none") if verdict(differences[f"{mode}-{part}"]) == "<"]
        for mode in ("late", "early")
    }
    said = [f"{m} below {' and '.join(p)}" for m, p in below.items() if p]
    held = not said
    sentence = (
        f"State `{state}`: every fused mode at least its parts (state alone, images alone) "
        f"{'held' if held else 'did not hold: ' + '; '.join(said)}."
    )
    return {"fused_at_least_parts_held": held, "below": below, "sentence": sentence}


def drive_intervals(
    per_seed: Sequence[Sequence[Mapping[str, Any]]], *, resamples: int = 2000, seed: int = 0
) -> dict[str, list[float]]:
    """95 % bootstrap intervals of route completion (the mean over episodes) and infractions per km
    (collisions and leaving the road over the km driven), from each seed's episode records
    (`route_completion`, `distance_m`, `collision`, `offroad`): the seeds are resampled, then the
    episodes within each, with a fixed generator so a rerun gives the same interval."""
    rng = np.random.default_rng(seed)
    tables = [
        np.array(
            [
                [r["route_completion"], r["distance_m"], float(r["collision"] or r["offroad"])]
                for r in episodes
            ]
        )
        for episodes in per_seed
    ]
    completion, per_km = [], []
    for _ in range(resamples):
        rows = np.vstack(
            [
                tables[i][rng.integers(0, len(tables[i]), len(tables[i]))]
                for i in rng.integers(0, len(tables), len(tables))
            ]
        )
        completion.append(rows[:, 0].mean())
        km = rows[:, 1].sum() / 1000.0
        per_km.append(rows[:, 2].sum() / km if km > 0 else np.inf)
    return {
        "route_completion_ci": [
            float(np.percentile(completion, 2.5)),
            float(np.percentile(completion, 97.5)),
        ],
        "infractions_per_km_ci": [float(np.percentile(per_km, 2.5)), float(np.percentile(per_km, 97.5))],
    }


def paired_score_differences(
    scores: Mapping[str, FloatArray],
    pairs: Sequence[tuple[str, str]],
    *,
    resamples: int = 2000,
    seed: int = 0,
    block: int = 1,
) -> dict[str, dict[str, Any]]:
    """{"a vs b": {"difference", "low", "high"}}: the mean over seeds and windows of a - b for (S, W) arrays
    of per-window scores (MS-SSIM at one horizon) scored on the same windows, with a 95 % bootstrap
    interval resampling seeds and windows together (fixed generator: a rerun gives the same interval).
    Windows spread evenly over the split are resampled one by one (block 1); consecutive windows, which
    overlap, in blocks of `block` (as `paired_differences` does)."""
    rng = np.random.default_rng(seed)
    first = next(iter(scores.values()))
    seeds, windows = first.shape
    blocks = _blocks(windows, block)
    draws: dict[str, list[float]] = {f"{a} vs {b}": [] for a, b in pairs}
    for _ in range(resamples):
        s = rng.integers(0, seeds, seeds)
        w = np.concatenate([blocks[i] for i in rng.integers(0, len(blocks), len(blocks))])
        for a, b in pairs:
            draws[f"{a} vs {b}"].append(float((scores[a][s][:, w] - scores[b][s][:, w]).mean()))
    out = {}
    for a, b in pairs:
        low, high = np.percentile(draws[f"{a} vs {b}"], [2.5, 97.5])
        out[f"{a} vs {b}"] = {
            "difference": float((scores[a] - scores[b]).mean()),
            "low": float(low),
            "high": float(high),
            "resamples": resamples,
            "seeds": seeds,
            "windows": windows,
        }
    return out


def paired_completion_difference(
    after: Sequence[Sequence[Mapping[str, Any]]],
    before: Sequence[Sequence[Mapping[str, Any]]],
    *,
    key: str = "route_completion",
    resamples: int = 2000,
    seed: int = 0,
) -> dict[str, float]:
    """`key` (route completion) `after` − `before` on the same episodes (each seed's records in one
    episode order): the mean and its 95 % bootstrap interval, seeds resampled, then episodes, an
    episode's two rows kept together (`difference`, `low`, `high`, as `verdict` and `_say` read them)."""
    diffs = [
        np.array([a[key] - b[key] for a, b in zip(sa, sb, strict=True)])
        for sa, sb in zip(after, before, strict=True)
    ]
    means = _resampled_means(diffs, resamples, seed)
    return {
        "difference": float(np.concatenate(diffs).mean()),
        "low": float(np.percentile(means, 2.5)),
        "high": float(np.percentile(means, 97.5)),
    }


def difference_sentence(a: str, b: str, interval: Mapping[str, float]) -> str:
    """'a − b = +1.00 [+0.20, +1.80]', ' (a tie)' where 0 is inside."""
    return _say(a, b, interval)


def dagger_sentence(label: str, interval: Mapping[str, float]) -> str:
    """'DAgger − behaviour cloning = +0.15 [+0.02, +0.29]' for `label`, ' (a tie)' where 0 is inside."""
    return f"{label}: " + _say("DAgger", "behaviour cloning", interval)


def mean_interval(
    per_seed: Sequence[Sequence[float]], *, resamples: int = 2000, seed: int = 0
) -> list[float]:
    """95 % bootstrap interval of the mean of per-episode values (an RL episode's reward): seeds
    resampled, then the episodes within each, with a fixed generator."""
    means = _resampled_means([np.asarray(v, np.float64) for v in per_seed], resamples, seed)
    return [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]


def _resampled_means(tables: Sequence[FloatArray], resamples: int, seed: int) -> FloatArray:
    """The mean of each of `resamples` bootstrap samples: seeds (tables) drawn with replacement, then the
    episodes (rows) within each drawn seed, from a fixed generator."""
    rng = np.random.default_rng(seed)
    return np.array([
        np.concatenate([tables[i][rng.integers(0, len(tables[i]), len(tables[i]))]
                        for i in rng.integers(0, len(tables), len(tables))]).mean()
        for _ in range(resamples)
    ])  # fmt: skip
