"""Worker processes that die with the build, however the build dies (SIGKILL, the OOM killer included).

A build's pool (pipeline.py) runs its workers and its Manager as children of multiprocessing's
forkserver, not of the build: when the build is killed outright, nothing tells them, and each holds
the forkserver's "alive" pipe open, so the forkserver (and through it the resource tracker) waits on
them in turn. Left alone they ran on for half an hour, still writing into the dead build's temporary
folder. Two lines hold them:

- a lifeline: a pipe whose write end only the build holds. Each worker (and the Manager) blocks a
  daemon thread on the read end; the build's death closes the write end, the read returns EOF and
  the process exits at once (os._exit: its drive's half-written shard lies in a folder the next build
  removes). Then nothing holds the forkserver's pipe, so it exits, and the resource tracker with it.
- on Linux, the parent-death signal (prctl PR_SET_PDEATHSIG, SIGKILL): a process whose parent, the
  forkserver, is killed goes too.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
from multiprocessing.connection import Connection
from multiprocessing.context import BaseContext

PR_SET_PDEATHSIG = 1  # linux/prctl.h


class Lifeline:
    """The pipe: `read` goes to every process started for the build (as an initializer argument),
    the write end stays in the build; `close` when they are gone."""

    def __init__(self, context: BaseContext) -> None:
        self.read, self._write = context.Pipe(duplex=False)

    def close(self) -> None:
        self._write.close()
        self.read.close()


def hold(read: Connection) -> None:
    """In a process started for the build: exit when the build is gone (see the module docstring)."""
    die_with_parent()
    threading.Thread(target=_watch, args=(read,), name="karnet-lifeline", daemon=True).start()


def die_with_parent() -> None:
    """Ask the kernel to SIGKILL this process when its parent dies (Linux; elsewhere the lifeline alone)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError:
        return
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)


def _watch(read: Connection) -> None:
    with contextlib.suppress(EOFError, OSError):
        read.recv_bytes()  # nothing is ever sent: this returns only at EOF, when the build has died
    os._exit(1)  # at once, without cleanup: the build that would use our results is gone
