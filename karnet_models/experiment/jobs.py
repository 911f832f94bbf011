"""Training stages side by side: a graph of jobs run on up to `workers` processes, one per core.

`karnet reproduce` trains its stages on one torch thread (`profiles.THREADS`: these models are small,
and two threads wait on each other at every op), which left the second core idle. Most stages do not
need each other (the states-alone heads need no autoencoder, the six KARNets need only it, each head
only its KARNet), so they run in parallel processes instead. A job follows from its arguments alone (every
stage seeds itself, `loop.deterministic`) and computes with the caller's torch thread count, so the
results are the same for any number of workers; they come back by key, and the caller reads them in
its own order.

The workers send their training progress back over a queue (throttled), so the caller's bars move as
they would in one process. Like `closed_loop.side_by_side`, an error or Ctrl-C kills the workers at
once, and they die with this process (`build.lifeline`).
"""

from __future__ import annotations

import multiprocessing
import queue
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from karnet_data.build.lifeline import Lifeline
from karnet_models.experiment.closed_loop.side_by_side import start_worker, torch_threads
from karnet_models.training.loop import Progress as Event
from karnet_models.training.loop import ProgressFn

Notify = Callable[[str], None]
Bars = Callable[[str], ProgressFn | None]  # a bar per label (None: none drawn)
Work = Callable[[ProgressFn | None], Any]  # module-level or a partial of one: pickled to the worker

BAR_INTERVAL_S = 0.25  # a worker sends at most this often per job (a classifier step takes ~1 ms)


@dataclass(frozen=True)
class Job:
    key: str  # unique in the graph
    label: str  # the bar's text
    work: Work  # called with the job's progress callback; returns something picklable
    needs: tuple[str, ...] = ()  # keys of the jobs that must be done first
    say: str | None = None  # told (notify) when the job starts


def run_jobs(
    jobs: Sequence[Job], workers: int, notify: Notify, bars: Bars, preload: Sequence[str] = ()
) -> dict[str, Any]:
    """Each job once its needs are done, the earliest in `jobs` first among those ready; {key: result}.
    One worker runs them here, in order. `preload`: modules the workers import once, before forking."""
    _check(jobs)
    if workers <= 1 or len(jobs) <= 1:
        return {job.key: _inline(job, notify, bars) for job in jobs}
    context = multiprocessing.get_context("forkserver")  # not fork: torch keeps process-wide state
    context.set_forkserver_preload(list(preload))
    lifeline, events = Lifeline(context), context.Queue()
    pool = ProcessPoolExecutor(
        workers, mp_context=context, initializer=_start, initargs=(torch_threads(), lifeline.read, events)
    )
    finished = False
    try:
        results = _schedule(jobs, pool, workers, events, notify, {j.key: bars(j.label) for j in jobs})
        finished = True
        return results
    finally:
        if not finished:  # do not wait for the running stages: their results would be thrown away
            for process in list(pool._processes.values()):
                process.kill()
        pool.shutdown(wait=finished, cancel_futures=True)
        lifeline.close()
        events.close()


def _check(jobs: Sequence[Job]) -> None:
    keys = [job.key for job in jobs]
    if len(set(keys)) != len(keys):
        raise ValueError(f"jobs with the same key: {sorted(k for k in keys if keys.count(k) > 1)}")
    seen: set[str] = set()
    for job in jobs:  # a job needs only earlier ones: no cycle, and one worker can run them in order
        missing = [n for n in job.needs if n not in seen]
        if missing:
            raise ValueError(f"job {job.key} needs {missing}, which do not come before it")
        seen.add(job.key)


def _inline(job: Job, notify: Notify, bars: Bars) -> Any:
    if job.say:
        notify(job.say)
    return job.work(bars(job.label))


def _schedule(
    jobs: Sequence[Job],
    pool: ProcessPoolExecutor,
    workers: int,
    events: Any,
    notify: Notify,
    bars: dict[str, ProgressFn | None],
) -> dict[str, Any]:
    """At most `workers` jobs in flight (so the list's order is the order of start), the bars fed."""
    waiting, running, done = list(jobs), dict[Future[Any], str](), dict[str, Any]()
    while waiting or running:
        for job in [j for j in waiting if all(n in done for n in j.needs)][: workers - len(running)]:
            waiting.remove(job)
            if job.say:
                notify(job.say)
            running[pool.submit(_run, job.work, job.key)] = job.key
        finished, _ = wait(running, timeout=BAR_INTERVAL_S, return_when=FIRST_COMPLETED)
        _draw(events, bars)
        for future in finished:
            done[running.pop(future)] = future.result()  # a stage's error is raised here
    _draw(events, bars)
    return done


def _draw(events: Any, bars: dict[str, ProgressFn | None]) -> None:
    while True:
        try:
            key, event = events.get_nowait()
        except queue.Empty:
            return
        bar = bars[key]
        if bar is not None:
            bar(event)


_events: Any = None  # a worker's queue back to the caller


def _start(threads: int | None, lifeline: Connection, events: Any) -> None:
    global _events
    start_worker(threads, lifeline)
    _events = events


def _run(work: Work, key: str) -> Any:
    return work(_Sender(key))


class _Sender:
    """A worker's progress callback: the job's latest step, at most every BAR_INTERVAL_S, and its last."""

    def __init__(self, key: str) -> None:
        self.key, self.sent = key, 0.0

    def __call__(self, event: Event) -> None:
        now = time.monotonic()
        if now - self.sent >= BAR_INTERVAL_S or event.step >= event.total:
            self.sent = now
            _events.put((self.key, event))
