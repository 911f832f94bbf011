"""One base error for karnet. Messages name the file, the bad value and the fix."""

from __future__ import annotations

import errno
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


class KarnetError(Exception):
    """Base class: the CLI prints these as one line and exits 1."""


class ConfigError(KarnetError):
    """A configuration value is out of range or inconsistent."""


class SourceError(KarnetError):
    """A source file cannot be read or lacks what the recipe needs."""


class DatasetError(KarnetError):
    """A dataset folder is missing, incomplete or does not match its manifest."""


class WriteError(KarnetError):
    """The disk refused a write: full, read-only, or not ours to write (`writing`)."""


# errno -> what to do about it; any other OSError is not the disk's refusal and keeps its traceback
_REFUSALS = {
    errno.ENOSPC: "free some space there or choose another location",
    errno.EDQUOT: "free some space there (the disk quota is reached) or choose another location",
    errno.EFBIG: "the file is too large for that file system: choose another location",
    errno.EROFS: "the file system is read-only: choose a writable location",
    errno.EACCES: "choose a location you may write (or change its permissions)",
    errno.EPERM: "choose a location you may write (or change its permissions)",
}
# pyarrow and torch put the C errno in the text only: "[errno 28] No space left on device"
_ERRNO_IN_TEXT = re.compile(r"\[errno (\d+)\]", re.IGNORECASE)


def refused_write(err: BaseException) -> int | None:
    """The errno of `err` when it is a disk refusing a write (full, read-only, permission), else None."""
    code = err.errno if isinstance(err, OSError) else None
    if code is None and isinstance(err, OSError | RuntimeError):
        found = _ERRNO_IN_TEXT.search(str(err))
        code = int(found.group(1)) if found else None
    return code if code in _REFUSALS else None


def write_error(
    err: BaseException, where: Path | str | None = None, *, within: Path | None = None
) -> WriteError | None:
    """The one-line WriteError for `err` (None when it is not a refused write), naming `where` or else
    the file the system named. `within`: a permission error on a file outside it is a read, not a
    write (a bag that cannot be opened), and is left to its reader."""
    code = refused_write(err)
    if code is None:
        return None
    filename = getattr(err, "filename", None)
    if code in (errno.EACCES, errno.EPERM) and not _inside(filename, within):
        return None
    named = where if where is not None else filename
    return WriteError(f"{named or 'a file'}: cannot write ({os.strerror(code)}); {_REFUSALS[code]}")


def _inside(filename: object, within: Path | None) -> bool:
    if within is None or not isinstance(filename, str | bytes):
        return True
    return Path(os.fsdecode(filename)).resolve().is_relative_to(within.resolve())


@contextmanager
def writing(where: Path | str | None = None, *, within: Path | None = None) -> Iterator[None]:
    """A full, read-only or forbidden disk inside the block becomes one WriteError naming `where` (or
    the file the system named); every other error passes unchanged (see `write_error` for `within`).
    Callers remove their own temporary files (their `finally`), so nothing half-written stays."""
    try:
        yield
    except (OSError, RuntimeError) as err:  # torch reports a failed write as a RuntimeError
        converted = write_error(err, where, within=within)
        if converted is None:
            raise
        raise converted from None
