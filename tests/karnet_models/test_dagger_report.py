"""The DAgger part of `reproduce --drive`'s report: each round against cloning on its own episodes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from karnet_models.experiment.drive_report import dagger_lines, round_gains, scored_episodes


def _results(round_eval_episodes: int | None) -> dict[str, Any]:
    """Two seeds, 4 episodes, 2 rounds; cloning's episodes are easy first, hard last."""
    cloning = [[0.9, 0.9, 0.1, 0.1], [0.8, 0.8, 0.0, 0.0]]
    rounds = {  # round 1 on the first 2 episodes only, where set
        "route_completion_round_0_per_seed": [0.5, 0.4],
        "route_completion_round_1_per_seed": [0.95, 0.9] if round_eval_episodes else [0.6, 0.5],
        "route_completion_round_2_per_seed": [0.7, 0.6],
    }
    means = {k.replace("_per_seed", "_mean"): sum(v) / 2 for k, v in rounds.items()}
    frames = {f"frames_round_{r}_mean": 100.0 * (r + 1) for r in range(3)}
    cell = rounds | means | frames | {"minus_cloning": {"difference": 0.2, "low": 0.1, "high": 0.3}}
    return {
        "episodes": 4,
        "dagger_rounds": 2,
        "default_state": "ego",
        "drive_experiment": {"dagger": {"round_eval_episodes": round_eval_episodes}},
        "dagger_by_state": {"ego": {"none": cell}},
        "per_seed": [{"ego": {"none": {"route_completion_per_episode": c}}} for c in cloning],
    }


def test_a_round_on_fewer_episodes_is_compared_with_cloning_on_the_same_ones() -> None:
    results = _results(round_eval_episodes=2)
    assert [scored_episodes(results, r) for r in range(3)] == [4, 2, 4]
    # round 1: 0.95 - 0.9 and 0.9 - 0.8 on the two easy episodes, not against cloning's mean of all four
    assert round_gains(results, "ego", "none") == pytest.approx([0.0, 0.075, 0.2])


def test_without_a_subset_every_round_is_compared_on_every_episode(tmp_path: Path) -> None:
    results = _results(round_eval_episodes=None)
    assert round_gains(results, "ego", "none") == pytest.approx([0.0, 0.1, 0.2])
    lines = "\n".join(dagger_lines(results, tmp_path))
    assert "scored on the first" not in lines and (tmp_path / "dagger.png").is_file()
    assert "| none (ego) | 0.450 (+0.000; 100 frames) | 0.550 (+0.100; 200 frames) |" in lines


def test_the_report_says_which_rounds_drove_fewer_episodes(tmp_path: Path) -> None:
    lines = "\n".join(dagger_lines(_results(round_eval_episodes=2), tmp_path))
    assert "Round 1 is scored on the first 2 of the 4 held-out episodes" in lines
    assert "rounds 0\nand 2 on all 4." in lines
