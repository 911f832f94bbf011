"""experiment.jobs: the stage graph gives the same results on one worker and on two, runs a job only
after what it needs, brings every job's last progress event back, and raises a stage's error."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest

from karnet_models.experiment.jobs import Job, run_jobs
from karnet_models.training.loop import Progress, ProgressFn


def _write(path: Path, value: int, bar: ProgressFn | None) -> int:
    for step in range(1, 4):
        if bar is not None:
            bar(Progress(step=step, total=3, epoch=0, loss=float(value)))
    path.write_text(str(value))
    return value


def _read_twice(path: Path, bar: ProgressFn | None) -> int:
    return 2 * int(path.read_text())  # fails unless the job it needs has written it


def _fail(bar: ProgressFn | None) -> None:
    raise RuntimeError("stage broke")


def _graph(tmp_path: Path) -> list[Job]:
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    return [
        Job("a", "write a", functools.partial(_write, a, 3), say="a starts"),
        Job("b", "write b", functools.partial(_write, b, 5)),
        Job("a2", "read a", functools.partial(_read_twice, a), needs=("a",)),
        Job("b2", "read b", functools.partial(_read_twice, b), needs=("b",)),
    ]


@pytest.mark.parametrize("workers", [1, 2])
def test_jobs_give_the_same_results_for_any_worker_count(tmp_path: Path, workers: int) -> None:
    events: dict[str, list[Progress]] = {}
    told: list[str] = []

    def bars(label: str) -> ProgressFn:
        return events.setdefault(label, []).append

    results = run_jobs(_graph(tmp_path), workers, told.append, bars)
    assert results == {"a": 3, "b": 5, "a2": 6, "b2": 10}
    assert told == ["a starts"]
    for label in ("write a", "write b"):  # throttled in a worker, but the last step always comes back
        assert events[label][-1].step == 3 and events[label][-1].loss in (3.0, 5.0)


def test_a_job_must_come_after_what_it_needs_and_keys_are_unique(tmp_path: Path) -> None:
    a, _, a2, _ = _graph(tmp_path)
    with pytest.raises(ValueError, match="job a2 needs \\['a'\\], which do not come before it"):
        run_jobs([a2, a], 1, print, lambda label: None)
    with pytest.raises(ValueError, match="the same key"):
        run_jobs([a, a], 2, print, lambda label: None)
    assert not (tmp_path / "a.txt").exists()  # checked before anything runs


def test_a_stage_error_in_a_worker_is_raised_to_the_caller(tmp_path: Path) -> None:
    jobs = [*_graph(tmp_path)[:2], Job("broken", "broken", _fail)]
    with pytest.raises(RuntimeError, match="stage broke"):
        run_jobs(jobs, 2, print, lambda label: None)
