"""Paired bootstrap differences between modes, and the sentence that reads them (ties included)."""

from __future__ import annotations

import numpy as np
import pytest

from karnet_models.experiment.stats import (
    PAIRS,
    balanced_accuracies,
    order_sentence,
    paired_differences,
    parts_sentence,
    verdict,
)
from karnet_models.metrics import balanced_accuracy, confusion_matrix

RNG = np.random.default_rng(3)
TRUE = np.repeat(np.arange(4), 50).astype(np.int64)  # 200 windows, 4 classes


def _noisy(correct_share: float, seeds: int, seed: int) -> np.ndarray:
    """(S, N) predictions right on about `correct_share` of the windows, wrong (uniform) otherwise."""
    rng = np.random.default_rng(seed)
    right = rng.random((seeds, len(TRUE))) < correct_share
    return np.where(right, TRUE, rng.integers(0, 4, (seeds, len(TRUE)))).astype(np.int64)


def test_vectorised_balanced_accuracy_equals_the_confusion_matrix_one() -> None:
    predicted = _noisy(0.5, 3, 1)
    expected = [balanced_accuracy(confusion_matrix(TRUE, row, 9)) for row in predicted]
    assert balanced_accuracies(TRUE, predicted) == pytest.approx(expected)


def test_a_clearly_better_mode_gets_an_interval_above_zero_and_equal_modes_a_tie() -> None:
    predictions = {"none": _noisy(0.2, 3, 1), "late": _noisy(0.8, 3, 2), "early": _noisy(0.8, 3, 2)}
    d = paired_differences(TRUE, predictions, PAIRS, resamples=300, block=10)
    assert d["late-none"]["low"] > 0 and verdict(d["late-none"]) == ">"
    assert d["early-late"] == {**d["early-late"], "difference": 0.0, "low": 0.0, "high": 0.0}
    assert verdict(d["early-late"]) == "="
    assert d["late-none"]["difference"] == pytest.approx(
        float(
            np.mean(
                balanced_accuracies(TRUE, predictions["late"])
                - balanced_accuracies(TRUE, predictions["none"])
            )
        )
    )


def test_the_bootstrap_is_fixed_by_its_seed() -> None:
    predictions = {"none": _noisy(0.4, 2, 1), "late": _noisy(0.5, 2, 2), "early": _noisy(0.45, 2, 3)}
    first = paired_differences(TRUE, predictions, PAIRS, resamples=100, block=20, seed=0)
    assert paired_differences(TRUE, predictions, PAIRS, resamples=100, block=20, seed=0) == first
    assert paired_differences(TRUE, predictions, PAIRS, resamples=100, block=20, seed=1) != first


def _interval(difference: float, low: float, high: float) -> dict[str, float]:
    return {"difference": difference, "low": low, "high": high}


def test_the_sentence_says_the_order_held_only_when_both_steps_exclude_zero() -> None:
    held = order_sentence(
        "ego",
        {
            "early-late": _interval(0.05, 0.01, 0.09),
            "late-none": _interval(0.41, 0.35, 0.47),
            "early-none": _interval(0.46, 0.40, 0.52),
        },
    )
    assert held["order_early_late_none_held"]
    assert held["sentence"].startswith(
        "State `ego`: early > late > none held: late − none = +0.41 [+0.35, +0.47]"
    )


def test_the_sentence_names_a_tie_and_what_the_data_support() -> None:
    tie = order_sentence(
        "paper",
        {
            "early-late": _interval(-0.03, -0.08, 0.02),
            "late-none": _interval(0.41, 0.35, 0.47),
            "early-none": _interval(0.38, 0.31, 0.45),
        },
    )
    assert not tie["order_early_late_none_held"]
    assert (
        "did not hold: late − none = +0.41 [+0.35, +0.47], early − late = −0.03 [−0.08, +0.02] (a tie)"
        in (tie["sentence"])
    )
    assert "What the data support: early and late tie; late > none; early > none." in tie["sentence"]
    assert tie["verdicts"] == {"early-late": "=", "late-none": ">"}


def test_a_fused_mode_is_below_its_parts_only_where_the_whole_interval_is() -> None:
    differences = {
        "late-ekf_only": _interval(-0.02, -0.06, 0.01),  # a tie: not below
        "late-none": _interval(0.10, 0.04, 0.15),
        "early-ekf_only": _interval(-0.09, -0.14, -0.03),  # below the state alone
        "early-none": _interval(0.05, 0.01, 0.09),
    }
    parts = parts_sentence("ego", differences)
    assert not parts["fused_at_least_parts_held"]
    assert parts["below"] == {"late": [], "early": ["ekf_only"]}
    assert parts["sentence"].endswith("did not hold: early below ekf_only.")
    differences["early-ekf_only"] = _interval(-0.01, -0.05, 0.02)
    assert parts_sentence("ego", differences)["fused_at_least_parts_held"]


def test_the_paired_completion_difference_is_exact_for_a_constant_shift() -> None:
    from karnet_models.experiment.stats import dagger_sentence, paired_completion_difference

    before = [
        [{"route_completion": v} for v in (0.1, 0.5, 0.3)],
        [{"route_completion": v} for v in (0.2, 0.4)],
    ]
    after = [[{"route_completion": r["route_completion"] + 0.25} for r in seed] for seed in before]
    shift = paired_completion_difference(after, before)
    assert shift == pytest.approx({"difference": 0.25, "low": 0.25, "high": 0.25})
    assert dagger_sentence("none", shift) == "none: DAgger − behaviour cloning = +0.25 [+0.25, +0.25]"
    same = paired_completion_difference(before, before)
    assert dagger_sentence("none", same).endswith("(a tie)")


def test_score_differences_resample_consecutive_windows_in_blocks() -> None:
    """Windows that overlap (runs of equal values here) are resampled in blocks: the interval widens to
    what the runs allow; one block of every window leaves nothing to resample but the seeds."""
    from karnet_models.experiment.stats import paired_score_differences

    runs = np.repeat(np.random.default_rng(0).normal(size=10), 20)  # 10 runs of 20 equal windows
    scores = {"a": runs[None, :], "b": np.zeros((1, 200))}
    plain = paired_score_differences(scores, [("a", "b")], resamples=400)["a vs b"]
    blocked = paired_score_differences(scores, [("a", "b")], resamples=400, block=20)["a vs b"]
    assert blocked["difference"] == plain["difference"] == pytest.approx(runs.mean())
    assert blocked["high"] - blocked["low"] > 3 * (plain["high"] - plain["low"])
    whole = paired_score_differences(scores, [("a", "b")], resamples=50, block=200)["a vs b"]
    assert whole["low"] == pytest.approx(whole["high"]) == pytest.approx(runs.mean())
