"""Datasets on object storage: built in a local temporary folder, then uploaded with the manifest last.

An object store has no atomic rename, so the manifest (meta/manifest.json) is the commit point: every
reader opens a remote dataset manifest first (format/dataset.py), and a prefix without one is not a
dataset, whatever else it holds. `Destination` wraps a build whose `--out` is a URL:

1. The destination is checked before the build starts: a bucket-level URL, a missing bucket and a prefix
   holding anything but a karnet dataset's files are refused; a dataset (or an upload that never wrote
   its manifest) is replaced only with `--overwrite`.
2. A new destination is uploaded into directly: nothing there needs protecting, and a second copy would
   double the requests. An existing dataset is replaced through a staging prefix beside it
   (`.NAME.staging-TOKEN`): the new files are uploaded there while the old dataset stays readable, then
   the old manifest is deleted first (the old dataset stops being one), its files next, and the staged
   files are copied into place server-side; `--overwrite`'s "only once the new one is complete" holds
   for the long part, the upload.
3. Every file's size is checked against the local build, then the manifest is written and the dataset
   opened as any reader would (its listed sizes and the meta files' sha256).

What the prefix held when the build started is recorded (its listing, the manifest's bytes), and the
upload refuses to start if it changed meanwhile: a commit never replaces what it did not find. If
the replacement fails once the old manifest is deleted, the error says so: the prefix is no longer a
dataset, the new build is whole under the staging prefix (kept), and a rerun of the same command
finishes the job.

An interrupted publish removes what it uploaded (the new files, or the staging prefix); a process
killed outright (SIGKILL, power loss) may leave files without a manifest, which are no dataset: the
next publish refuses them without `--overwrite` ("an unfinished upload") and names any staging prefix
left beside them. Its local build in TMPDIR (`karnet-upload-PID-*`) is removed by the next upload on
the machine, once that pid is gone. Two writers to one prefix at once are not supported.
"""

from __future__ import annotations

import logging
import os
import secrets
import shutil
import time
import weakref
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.fs as pafs

from karnet_data.build.destination import scratch_folder
from karnet_data.errors import DatasetError
from karnet_data.format.dataset import open_dataset
from karnet_data.format.schema import (
    CARD_PATH,
    DATA_DIR,
    MANIFEST_PATH,
    MCAP_DIR,
    META_DIR,
    SHEETS_DIR,
)
from karnet_data.format.store import CHECK_ACCESS, Store, open_store

log = logging.getLogger(__name__)

LAYOUT = (f"{DATA_DIR}/", f"{META_DIR}/", f"{MCAP_DIR}/", f"{SHEETS_DIR}/")  # plus the card


SCRATCH_PREFIX = "karnet-upload-"  # + the pid (destination.scratch_folder)


class PublishError(DatasetError):
    """A dataset cannot be uploaded to, or replaced at, a remote location."""


@dataclass(frozen=True)
class Upload:
    """What a publish wrote: files and bytes, the seconds it took, and whether it staged."""

    where: str
    version_id: str
    files: int
    bytes: int
    seconds: float
    staged: bool


class Destination:
    """Where a build whose `--out` is `location` writes (`path`) and what to print (`where`).

    A local `location` is the build's own (build/destination.py checks it). A URL is checked now,
    before any drive is read; the build goes into a temporary folder (TMPDIR chooses the disk) that
    `publish` uploads and removes, or that is removed when the object goes if the build failed.
    """

    def __init__(self, location: str | Path, *, overwrite: bool) -> None:
        self.overwrite = overwrite
        self.store: Store | None = None
        store = open_store(location)  # a path or a file:// URL is local
        if store.local is not None:
            self.path, self.where = store.local, store.where
            return
        self.store = store
        check_remote(store, overwrite=overwrite)
        self.found = remote_state(store)  # publish refuses to replace anything else
        scratch = scratch_folder(SCRATCH_PREFIX)
        self._cleanup = weakref.finalize(self, shutil.rmtree, scratch, ignore_errors=True)
        self.path, self.where = scratch / "dataset", self.store.where

    def publish(self) -> Upload | None:
        """Upload the finished build to the URL (None for a local destination), then remove it here."""
        if self.store is None:
            return None
        try:
            return publish(self.path, self.store, overwrite=self.overwrite, found=self.found)
        finally:
            self._cleanup()


def check_remote(store: Store, *, overwrite: bool) -> bool:
    """Refuse a remote destination a build must not write; True when a dataset (or an unfinished
    upload) is there to be replaced."""
    bucket, _, prefix = store.base.partition("/")
    if not prefix:
        raise PublishError(
            f"{store.where}: a whole bucket; give a prefix inside it ({store.where.rstrip('/')}/NAME)"
        )
    if _info(store, bucket).type == pafs.FileType.NotFound:
        raise PublishError(f"{store.where}: bucket {bucket!r} not found; create it first ({CHECK_ACCESS})")
    files = store.list_files()
    if not files:
        return False
    foreign = [f for f in files if not (f == CARD_PATH or f.startswith(LAYOUT))]
    if foreign:
        raise PublishError(
            f"{store.where}: holds objects that are not a karnet dataset's ({foreign[0]}); --overwrite "
            "replaces only datasets: choose a new prefix"
        )
    if not overwrite:
        what = "a dataset" if MANIFEST_PATH in files else "an unfinished upload (no manifest)"
        raise PublishError(f"{store.where}: already holds {what}; pass --overwrite to replace it")
    return True


@dataclass(frozen=True)
class RemoteState:
    """What a prefix held: every object and its size, and the manifest's bytes (None: no manifest)."""

    sizes: tuple[tuple[str, int], ...]
    manifest: bytes | None


def remote_state(store: Store) -> RemoteState:
    sizes = store.sizes()
    manifest = store.read_bytes(MANIFEST_PATH) if MANIFEST_PATH in sizes else None
    return RemoteState(tuple(sorted(sizes.items())), manifest)


def publish(
    local: Path, location: str | Store, *, overwrite: bool, found: RemoteState | None = None
) -> Upload:
    """Upload the finished dataset folder `local` to `location` (see the module docstring); `found`:
    what the destination held when the build started, which it must still hold."""
    store = open_store(location)
    start = time.perf_counter()
    sizes = {p.relative_to(local).as_posix(): p.stat().st_size for p in local.rglob("*") if p.is_file()}
    if MANIFEST_PATH not in sizes:
        raise PublishError(f"{local}: no {MANIFEST_PATH}; only a finished build is published")
    replace = check_remote(store, overwrite=overwrite)
    if found is not None and remote_state(store) != found:
        raise PublishError(
            f"{store.where}: changed during the build (another upload?); karnet replaces only what it found "
            "there, so nothing was uploaded: check it and run the build again"
        )
    staging = _staging(store) if replace else store
    _report_stale(store, staging)
    content = [f for f in sorted(sizes) if f != MANIFEST_PATH]
    removed = False  # the old manifest is gone: from then on the staged copy is the only whole one
    try:
        _upload(local, staging, content)
        _check_sizes(staging, sizes)
        if replace:
            _delete_manifest(store)  # the old dataset stops being one
            removed = True
            _delete_contents(store)
            _copy(staging, store, content)
            _check_sizes(store, sizes)
        _upload(local, store, [MANIFEST_PATH])  # the commit point
    except Exception as err:
        if not replace:  # the destination was empty: leave it so
            _delete_prefix(store, contents=True)
        if removed:
            raise PublishError(_kept(store, staging, err)) from None
        raise
    except BaseException:  # Ctrl-C and SIGTERM: the same, in a log line (the stop keeps its exit code)
        if not replace:
            _delete_prefix(store, contents=True)
        if removed:
            log.error("%s", _kept(store, staging, "stopped"))
        raise
    finally:
        if replace and not (removed and _unfinished(store)):
            _delete_prefix(staging)
    version_id = open_dataset(store).version_id  # as a reader opens it: listed sizes, meta sha256
    seconds = time.perf_counter() - start
    return Upload(store.where, version_id, len(sizes), sum(sizes.values()), seconds, replace)


def _kept(store: Store, staging: Store, why: object) -> str:
    return (
        f"{store.where}: no longer a dataset (its old manifest was deleted) and the new build was not put in "
        f"place ({_first_line(why)}); the new build is whole under {staging.where} (kept): rerun the same "
        "command (with --overwrite) to finish"
    )


def _first_line(why: object) -> str:
    text = str(why).strip()
    return text.splitlines()[0] if text else type(why).__name__


def _unfinished(store: Store) -> bool:
    """No manifest at `store` (not, or not yet, a dataset); True too when the store cannot say, so that
    the staged copy is kept rather than removed on a guess."""
    try:
        return MANIFEST_PATH not in store.list_files()
    except (OSError, pa.ArrowException, DatasetError):
        return True


def _info(store: Store, key: str) -> pafs.FileInfo:
    try:
        return store.filesystem.get_file_info(key)
    except (OSError, pa.ArrowException) as err:
        raise store.unreachable("", err) from None


def _staging(store: Store) -> Store:
    """A fresh prefix beside the destination (`bucket/.ds.staging-PID-RANDOM` for `bucket/ds`)."""
    parent, _, name = store.base.rpartition("/")
    token = f"{os.getpid()}-{secrets.token_hex(4)}"
    where = store.where.split("?", 1)[0].rstrip("/").rsplit("/", 1)[0]
    return Store(f"{where}/.{name}.staging-{token}", fs=store.fs, base=f"{parent}/.{name}.staging-{token}")


def _report_stale(store: Store, staging: Store) -> None:
    """Staging prefixes of this name left by killed processes: named, not removed (another machine may
    be uploading into one)."""
    parent, _, name = store.base.rpartition("/")
    selector = pafs.FileSelector(parent, recursive=False, allow_not_found=True)
    try:
        infos = store.filesystem.get_file_info(selector)
    except (OSError, pa.ArrowException):
        return
    stale = [i.path for i in infos if i.base_name.startswith(f".{name}.staging-") and i.path != staging.base]
    for path in stale:
        log.warning("%s: a staging prefix left by an interrupted upload; delete it when none runs", path)


def _upload(local: Path, store: Store, relpaths: list[str]) -> None:
    fs = store.filesystem
    for relpath in relpaths:
        try:
            pafs.copy_files(
                str(local / relpath),
                store.key(relpath),
                source_filesystem=pafs.LocalFileSystem(),
                destination_filesystem=fs,
            )
        except (OSError, pa.ArrowException) as err:
            raise _failed(store, relpath, "upload", err) from None


def _copy(source: Store, target: Store, relpaths: list[str]) -> None:
    """Server-side copies (S3 CopyObject): the bytes do not travel through this machine again."""
    fs = target.filesystem
    for relpath in relpaths:
        try:
            fs.copy_file(source.key(relpath), target.key(relpath))
        except (OSError, pa.ArrowException) as err:
            raise _failed(target, relpath, "copy", err) from None


def _check_sizes(store: Store, expected: dict[str, int]) -> None:
    """Every uploaded file is there with its local size (the manifest, not yet written, aside)."""
    found = store.sizes()
    for relpath, size in sorted(expected.items()):
        if relpath != MANIFEST_PATH and found.get(relpath) != size:
            raise PublishError(
                f"{store.show(relpath)}: {found.get(relpath, 'no')} bytes after the upload, {size} "
                "locally; nothing was committed (no manifest), run the build again"
            )


def _delete_manifest(store: Store) -> None:
    """The old manifest, first: a prefix without one is no dataset, so no reader takes a half-replaced one."""
    try:
        if store.is_file(MANIFEST_PATH):
            store.filesystem.delete_file(store.key(MANIFEST_PATH))
    except (OSError, pa.ArrowException) as err:
        raise _failed(store, "", "delete the old manifest at", err) from None


def _delete_contents(store: Store) -> None:
    """The old dataset's other files (their manifest already gone); a failure is reported by `publish`,
    which knows the prefix is no longer a dataset."""
    store.filesystem.delete_dir_contents(store.base, missing_dir_ok=True)


def _delete_prefix(store: Store, *, contents: bool = False) -> None:
    """Best effort, on the way out: the staging prefix, or (`contents`) a new upload that failed."""
    try:
        if contents:
            store.filesystem.delete_dir_contents(store.base, missing_dir_ok=True)
        else:
            store.filesystem.delete_dir(store.base)
    except (OSError, pa.ArrowException) as err:
        log.warning("%s: could not remove the unfinished upload (%s); delete it by hand", store.where, err)


def _failed(store: Store, relpath: str, verb: str, err: BaseException) -> PublishError:
    first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    where = store.show(relpath) if relpath else store.where
    return PublishError(f"cannot {verb} {where} ({first}); nothing was committed; {CHECK_ACCESS}")
