"""Closed-loop episodes side by side in worker processes, one per core.

An episode follows from its seed and the policy alone (`environment`: every generator is seeded from
it, and the policy is reset at its start), so the episodes of one process give the same results in
other processes: the results come back in the jobs' order, the same for any number of workers. The
workers compute with the caller's torch thread count, so a model's arithmetic does not change either.
The policy is sent once per worker (its initializer), the jobs are small.

The training of `karnet reproduce` runs on one thread (`profiles.THREADS`); driving the episodes on
every core is what keeps the others busy.
"""

from __future__ import annotations

import multiprocessing
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing.connection import Connection
from typing import Any, TypeVar

from karnet_data.build.lifeline import Lifeline, hold
from karnet_models.experiment.closed_loop.policies import Policy

Result = TypeVar("Result")

_policy: Policy | None = None  # a worker's


def run_side_by_side(
    job: Callable[..., Result], policy: Policy, args: Sequence[tuple[Any, ...]], workers: int
) -> Iterator[Result]:
    """`job(policy, *a)` for each `a` of `args`, in order, on up to `workers` processes (in this one for
    one worker or one job). `job` must be a module-level function (it is pickled by name). An error,
    Ctrl-C or a consumer that stops early kills the workers at once; they also die with this process
    (`build.lifeline`), so none drives on unseen."""
    if workers <= 1 or len(args) <= 1:
        for a in args:
            yield job(policy, *a)
        return
    # A forkserver, not fork: highway-env and torch keep process-wide state (pygame, thread pools).
    context = multiprocessing.get_context("forkserver")
    # workers fork from a server that imported these once (where this process starts the server)
    context.set_forkserver_preload(sorted({job.__module__, type(policy).__module__}))
    lifeline = Lifeline(context)
    pool = ProcessPoolExecutor(
        min(workers, len(args)), mp_context=context, initializer=_start,
        initargs=(policy, torch_threads(), lifeline.read),
    )  # fmt: skip
    finished = False
    try:
        futures = [pool.submit(_run, job, a) for a in args]
        for future in futures:
            yield future.result()
        finished = True
    finally:
        if not finished:  # the running episodes' results would be thrown away: do not wait for them
            for process in list(pool._processes.values()):
                process.kill()
        pool.shutdown(wait=finished, cancel_futures=True)
        lifeline.close()


def torch_threads() -> int | None:
    """The caller's torch thread count; None where it never imported torch (a policy without a model)."""
    torch = sys.modules.get("torch")
    return None if torch is None else int(torch.get_num_threads())


def start_worker(threads: int | None, lifeline: Connection) -> None:
    """A worker's first lines: Ctrl-C is the parent's to handle, exit with the parent, the parent's
    torch thread count (`torch_threads`) where it had one."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    hold(lifeline)
    if threads is not None:
        import torch

        torch.set_num_threads(threads)


def _start(policy: Policy, threads: int | None, lifeline: Connection) -> None:
    global _policy
    start_worker(threads, lifeline)
    _policy = policy


def _run(job: Callable[..., Result], args: tuple[Any, ...]) -> Result:
    assert _policy is not None, "a worker runs jobs after its initializer"
    return job(_policy, *args)
