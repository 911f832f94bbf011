"""Files written whole or not at all: a temporary file beside the target, renamed over it when complete.

A stop, a full disk or a read-only file system never leaves a half-written file at the target, and the
temporary file is removed on the way out (`.NAME.tmp-PID`, so two processes never share one).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from pathlib import Path

from karnet_data.errors import writing


def temporary_path(path: Path) -> Path:
    """Where `write_atomically` writes `path` before renaming it into place."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def write_atomically(path: Path, write: Callable[[Path], object]) -> Path:
    """`write(tmp)`, then `tmp` renamed to `path`; a refused write is one WriteError naming `path`."""
    tmp = temporary_path(path)
    try:
        with writing(path):
            write(tmp)
            os.replace(tmp, path)
    finally:
        discard(tmp)
    return path


def discard(path: Path) -> None:
    """Remove a temporary file if it is there; on a read-only disk even the attempt fails, and must not
    hide the error that brought us here."""
    with contextlib.suppress(OSError):
        path.unlink(missing_ok=True)


def write_text_atomically(path: Path, text: str) -> Path:
    return write_atomically(path, lambda tmp: tmp.write_text(text))
