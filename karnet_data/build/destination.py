"""Where a build may write: the rules for `--out`, and its temporary folders.

A build never deletes what it did not make. `--out` may be a new path, an empty folder, or (with
`--overwrite`) a karnet dataset, recognised by its meta files; any other folder is refused, and so is an
`--out` that is, holds or lies inside an input (`--overwrite` once deleted the bag being ingested).

The build happens in `.NAME.tmp-PID` beside `--out` and an old dataset is moved to `.NAME.old-PID` while
the new one takes its place, so only a process killed outright (SIGKILL, power loss) leaves either
behind; the next build to the same `--out` removes those of processes that no longer run. PIDs are
those of this machine: two machines building into one shared folder at once is not supported.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

from karnet_data.errors import DatasetError
from karnet_data.format.schema import DATA_DIR, INFO_PATH, MANIFEST_PATH, META_DIR

log = logging.getLogger(__name__)

DATASET_MARKERS = (INFO_PATH, MANIFEST_PATH)  # both present: a karnet dataset, safe to replace
TEMP_KINDS = ("tmp", "old")  # `.NAME.tmp-PID` (a build), `.NAME.old-PID` (a dataset being replaced)


def is_dataset(folder: Path) -> bool:
    """True for a folder karnet wrote: its meta/info.json and meta/manifest.json both exist."""
    return all((folder / marker).is_file() for marker in DATASET_MARKERS)


def check_destination(out: Path, *, overwrite: bool, inputs: Sequence[Path] = ()) -> Path:
    """Refuse an `out` a build must not write (see the module docstring); return it resolved."""
    target = out.resolve()
    if target.parent == target:
        raise DatasetError(f"{out}: a dataset cannot replace the file system root; choose another --out")
    if Path.cwd().resolve().is_relative_to(target):
        raise DatasetError(
            f"{out}: is the working folder (or holds it); run from outside it and pass --out PATH/{target.name}"
        )
    _check_inputs(out, target, inputs)
    if target.exists() and not target.is_dir():
        raise DatasetError(f"{out}: exists and is not a folder; choose another --out")
    if target.is_dir() and any(target.iterdir()):
        if not is_dataset(target):
            raise DatasetError(
                f"{out}: a non-empty folder that is not a karnet dataset (no {INFO_PATH} and {MANIFEST_PATH}); "
                "--overwrite replaces only datasets: choose a new or empty --out"
            )
        if not overwrite:
            raise DatasetError(f"{out}: already exists and is not empty; pass --overwrite to replace it")
    return target


def _check_inputs(out: Path, target: Path, inputs: Sequence[Path]) -> None:
    for given in inputs:
        source = given.resolve()
        if source == target:
            relation = "is"
        elif source.is_relative_to(target):
            relation = "holds"
        elif target.is_relative_to(source):
            relation = "lies inside"
        else:
            continue
        raise DatasetError(
            f"--out {out} {relation} the input {given}; choose an --out that neither holds nor lies inside "
            "an input"
        )


def temp_folder(target: Path) -> Path:
    """This process's build folder for `target`, created with its data/ and meta/ folders.

    Made before any drive is read, so a destination that cannot be written fails at once (it used to
    fail with a PermissionError after the whole build).
    """
    tmp = target.parent / f".{target.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        (tmp / DATA_DIR).mkdir(parents=True)
        (tmp / META_DIR).mkdir()
    except OSError as err:
        raise DatasetError(
            f"{target}: cannot write beside it in {target.parent} ({err.strerror}); choose a writable --out"
        ) from None
    if target.exists() and not os.access(target, os.W_OK | os.X_OK):
        shutil.rmtree(tmp, ignore_errors=True)
        raise DatasetError(f"{target}: not writable, so it cannot be replaced; choose a writable --out")
    return tmp


def replace(tmp: Path, target: Path) -> None:
    """Swap the finished build into place; the old dataset is removed only after the rename."""
    old = target.parent / f".{target.name}.old-{os.getpid()}"
    try:
        if target.exists():
            target.rename(old)
        tmp.rename(target)
    except OSError as err:
        if old.exists() and not target.exists():
            old.rename(target)  # put the previous dataset back
        raise DatasetError(f"{target}: cannot put the new dataset in place ({err.strerror})") from None
    shutil.rmtree(old, ignore_errors=True)


def remove_stale(target: Path) -> list[Path]:
    """Remove the temporary folders of `target` left by processes that no longer run; return them.

    A stale `.old-PID` is a previous dataset whose replacement never arrived: when `target` is gone
    it is moved back instead of removed.
    """
    pattern = re.compile(rf"\.{re.escape(target.name)}\.({'|'.join(TEMP_KINDS)})-(\d+)")
    removed = []
    for path in sorted(target.parent.glob(f".{glob_escape(target.name)}.*-*")):
        match = pattern.fullmatch(path.name)
        if match is None or _alive(int(match.group(2))):
            continue
        if match.group(1) == "old" and not target.exists() and is_dataset(path):
            path.rename(target)
            log.warning("restored %s from %s, left by a build that was killed", target, path.name)
            continue
        shutil.rmtree(path, ignore_errors=True)
        log.info("removed %s, left by process %s that no longer runs", path, match.group(2))
        removed.append(path)
    return removed


def scratch_folder(prefix: str) -> Path:
    """A new folder `{prefix}{pid}-XXXX` in TMPDIR, after removing those of processes that are gone (a
    build killed outright never runs its cleanup: `remove_abandoned`)."""
    remove_abandoned(Path(tempfile.gettempdir()), prefix)
    return Path(tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}-"))


def remove_abandoned(tmp: Path, prefix: str) -> list[Path]:
    """Remove the `scratch_folder`s under `tmp` whose process no longer runs; return them. A folder
    whose pid is alive (or taken by another process since) is left alone."""
    removed = []
    for folder in sorted(tmp.glob(f"{glob_escape(prefix)}*-*")):
        pid = folder.name[len(prefix) :].split("-", 1)[0]
        if not pid.isdigit() or not folder.is_dir() or _alive(int(pid)):
            continue
        shutil.rmtree(folder, ignore_errors=True)
        log.info("removed %s, left by process %s that no longer runs", folder, pid)
        removed.append(folder)
    return removed


def glob_escape(name: str) -> str:
    """`name` with glob's special characters taken literally."""
    return re.sub(r"([*?\[])", r"[\1]", name)


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, owned by another user
    return True
