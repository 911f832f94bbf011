"""Where a build may write: the rules for `--out`, and its temporary folders.

A build never deletes what it did not make. `--out` may be a new path, an empty folder, or (with
`--overwrite`) a karnet dataset, recognised by its meta files; any other folder is refused, and so is an
`--out` that is, holds or lies inside an input (`--overwrite` once deleted the bag being ingested).

A build claims `--out` before it reads anything (`claim`): an exclusive lock on `.NAME.lock` beside it
(flock, so the kernel drops it with the process, however it dies) and a record of what was there.
A second build to the same `--out` is refused while the first runs, and the commit (`Claim.commit`)
replaces only what the claim found: if anything else appeared at `--out` meanwhile (a folder, a file,
another dataset), the commit fails and leaves it untouched. The final rename never replaces anything
(renameat2 RENAME_NOREPLACE where the system has it).

The build happens in `.NAME.tmp-PID` beside `--out` and an old dataset is moved to `.NAME.old-PID` while
the new one takes its place, so only a process killed outright (SIGKILL, power loss) leaves either
behind; the next build to the same `--out` removes those of processes that no longer run. PIDs and
locks are those of this machine: two machines building into one shared folder at once is not supported.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import logging
import os
import re
import secrets
import shutil
import stat
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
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


@dataclass(frozen=True)
class Found:
    """What a path held: its kind in the words messages use, and what identifies it (device, inode;
    for a dataset also its manifest's inode, size and mtime, which any rewrite of it changes)."""

    kind: str  # "nothing", "a file", "an empty folder", "a dataset", "other files"
    identity: tuple[int, ...] = ()


def found_at(target: Path) -> Found:
    try:
        st = target.lstat()
    except FileNotFoundError:
        return Found("nothing")
    if not stat.S_ISDIR(st.st_mode):
        return Found("a file", (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns))
    if not any(target.iterdir()):
        return Found("an empty folder", (st.st_dev, st.st_ino))
    if is_dataset(target):
        m = (target / MANIFEST_PATH).stat()
        return Found("a dataset", (st.st_dev, st.st_ino, m.st_ino, m.st_size, m.st_mtime_ns))
    return Found("other files", (st.st_dev, st.st_ino))


@dataclass
class Claim:
    """`target` held by this process for one build: its lock, and what was there when it was claimed."""

    target: Path
    lock: Path
    found: Found
    _fd: int | None = field(default=None, repr=False)

    def commit(self, tmp: Path) -> None:
        """Put the finished build `tmp` in place of what the claim found; the old dataset is removed only
        after the rename. Anything else found there now is left untouched and the build refused."""
        target, before = self.target, self.found
        if (now := found_at(target)) != before:
            raise DatasetError(_changed(target, before, now))
        old = target.parent / f".{target.name}.old-{os.getpid()}"
        try:
            if before.kind == "an empty folder":
                target.rmdir()  # refused if a file appeared since the look above
            elif before.kind == "a dataset":
                target.rename(old)
            rename_noreplace(tmp, target)
        except OSError as err:
            _restore(target, old, before)
            if err.errno in (errno.EEXIST, errno.ENOTEMPTY):
                raise DatasetError(_changed(target, before, found_at(target))) from None
            raise DatasetError(f"{target}: cannot put the new dataset in place ({err.strerror})") from None
        shutil.rmtree(old, ignore_errors=True)

    def release(self) -> None:
        """Drop the lock (removing its file first, so a process waiting on the old file tries again)."""
        if self._fd is None:
            return
        with contextlib.suppress(OSError):  # a read-only disk: the kernel drops the lock all the same
            if _same_file(self._fd, self.lock):
                self.lock.unlink()
        os.close(self._fd)
        self._fd = None


def claim(out: Path, *, overwrite: bool, inputs: Sequence[Path] = ()) -> Claim:
    """`out` checked (`check_destination`), locked for this build, cleaned of what killed builds left
    (`remove_stale`) and checked again under the lock (a build that finished meanwhile may have put a
    dataset there); what it holds then is recorded."""
    target = check_destination(out, overwrite=overwrite, inputs=inputs)
    lock = target.parent / f".{target.name}.lock"
    fd = _lock(lock, target)
    try:
        remove_stale(target)  # may put back a dataset a killed build had moved aside: before the look
        check_destination(out, overwrite=overwrite, inputs=inputs)
        return Claim(target, lock, found_at(target), fd)
    except BaseException:
        Claim(target, lock, Found("nothing"), fd).release()
        raise


@contextmanager
def building(out: Path, *, overwrite: bool, inputs: Sequence[Path] = ()) -> Iterator[tuple[Path, Claim]]:
    """The build's temporary folder and its claim on `out`, made before any source is read; on the way
    out (also on a stop) the folder is removed and the claim released. Commit with `claim.commit(tmp)`."""
    claimed = claim(out, overwrite=overwrite, inputs=inputs)
    try:
        tmp = temp_folder(claimed.target)
        try:
            yield tmp, claimed
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    finally:
        claimed.release()


def _lock(lock: Path, target: Path) -> int:
    """An exclusive flock on `lock`, holding this pid and a token; a DatasetError if another holds it."""
    for _ in range(5):
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as err:
            raise DatasetError(
                f"{target}: cannot write beside it in {target.parent} ({err.strerror}); choose a writable --out"
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise DatasetError(
                f"{target}: another karnet process ({_holder(lock)}) is writing it now; wait for it to "
                "finish, or choose another --out"
            ) from None
        if _same_file(fd, lock):  # not a file its last holder removed between our open and our lock
            # the pid only names the holder in messages: a full disk fails the build later, in one line
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()} {secrets.token_hex(8)}\n".encode())
            return fd
        os.close(fd)
    raise DatasetError(f"{target}: its lock {lock} keeps changing; try again")


def _same_file(fd: int, path: Path) -> bool:
    try:
        st = path.stat()
    except FileNotFoundError:
        return False
    mine = os.fstat(fd)
    return (mine.st_dev, mine.st_ino) == (st.st_dev, st.st_ino)


def _holder(lock: Path) -> str:
    try:
        pid = lock.read_text().split()[0]
    except (OSError, IndexError):
        return "its lock " + str(lock)
    return f"pid {pid}, lock {lock}"


def _changed(target: Path, before: Found, now: Found) -> str:
    what = f"{now.kind} now" if now.kind != before.kind else f"{now.kind} now, not the same one"
    return (
        f"{target}: changed during the build (it held {before.kind} when the build started, {what}); "
        f"karnet replaces only what it found there, so {target} was left as it is and this build was "
        "discarded: check it and run the build again"
    )


def _restore(target: Path, old: Path, before: Found) -> None:
    """After a failed commit: the previous dataset back in place, or the empty folder made again."""
    if old.exists() and not target.exists():
        old.rename(target)
    elif before.kind == "an empty folder" and not os.path.lexists(target):
        target.mkdir()


_RENAME_NOREPLACE = 1
_AT_FDCWD = -100


def rename_noreplace(source: Path, target: Path) -> None:
    """Rename `source` to `target`, failing with FileExistsError if `target` exists (a plain rename
    would replace an empty folder or a file there). Atomic through renameat2 on Linux; elsewhere a
    check just before the rename."""
    renameat2 = getattr(_libc(), "renameat2", None)
    if renameat2 is not None:
        if renameat2(_AT_FDCWD, os.fsencode(source), _AT_FDCWD, os.fsencode(target), _RENAME_NOREPLACE) == 0:
            return
        code = ctypes.get_errno()
        if code not in (errno.ENOSYS, errno.EINVAL):  # no renameat2, or a file system without the flag
            raise OSError(code, os.strerror(code), str(target))
    if os.path.lexists(target):
        raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(target))
    source.rename(target)


def _libc() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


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
