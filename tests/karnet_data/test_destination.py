"""Where a build may write (build/destination.py): never over an input, never over a non-dataset folder,
checked before any drive is read, and no temporary folder of a dead process left behind."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest

from karnet_data.build.destination import (
    check_destination,
    is_dataset,
    remove_abandoned,
    remove_stale,
    scratch_folder,
)
from karnet_data.build.pipeline import build_dataset
from karnet_data.errors import DatasetError
from karnet_data.records import Drive
from karnet_data.stages.recipe import IngestConfig


class UnreadSource:
    """A source whose drives must not be read: every refusal comes before the build starts."""

    name = "unread"

    def drives(self) -> Sequence[Drive]:
        raise AssertionError("the source was read before the destination was checked")

    def describe(self) -> dict[str, Any]:
        return {}


def build(out: Path, *, overwrite: bool = False, inputs: Sequence[Path] = ()) -> None:
    build_dataset(UnreadSource(), IngestConfig(), out, overwrite=overwrite, inputs=inputs)


def fake_dataset(folder: Path) -> Path:
    (folder / "meta").mkdir(parents=True)
    (folder / "meta" / "info.json").write_text("{}")
    (folder / "meta" / "manifest.json").write_text("{}")
    return folder


def dead_pid() -> int:
    """The id of a process that has exited (and been reaped)."""
    child = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True)
    return int(child.stdout)


def test_overwrite_refuses_a_folder_that_is_not_a_dataset(tmp_path: Path) -> None:
    (tmp_path / "v").mkdir()
    (tmp_path / "v" / "a.bag").write_bytes(b"a recording")
    with pytest.raises(DatasetError, match=r"not a karnet dataset .*--overwrite replaces only datasets"):
        build(tmp_path / "v", overwrite=True)
    assert (tmp_path / "v" / "a.bag").read_bytes() == b"a recording"


def test_an_out_that_holds_an_input_is_refused_even_when_it_is_a_dataset(tmp_path: Path) -> None:
    out = fake_dataset(tmp_path / "ds")
    (out / "a.bag").write_bytes(b"a recording")
    with pytest.raises(DatasetError, match=r"--out .*ds holds the input .*a\.bag; choose an --out"):
        build(out, overwrite=True, inputs=[out / "a.bag"])
    assert (out / "a.bag").is_file()


@pytest.mark.parametrize(
    ("out", "inputs", "relation"),
    [("bags", ["bags"], "is"), ("bags/ds", ["bags"], "lies inside"), ("x/../bags", ["bags"], "is")],
)
def test_an_out_that_is_or_lies_inside_an_input_is_refused(
    tmp_path: Path, out: str, inputs: list[str], relation: str
) -> None:
    (tmp_path / "bags").mkdir()
    (tmp_path / "x").mkdir()
    with pytest.raises(DatasetError, match=f"{relation} the input"):
        build(tmp_path / out, inputs=[tmp_path / p for p in inputs])


def test_an_existing_dataset_is_replaced_only_with_overwrite(tmp_path: Path) -> None:
    out = fake_dataset(tmp_path / "ds")
    assert is_dataset(out)
    with pytest.raises(DatasetError, match="already exists and is not empty; pass --overwrite"):
        check_destination(out, overwrite=False)
    assert check_destination(out, overwrite=True) == out.resolve()


def test_the_working_folder_is_refused_as_out(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(fake_dataset(tmp_path / "ds"))
    with pytest.raises(DatasetError, match=r"is the working folder .*run from outside it"):
        build(Path("."), overwrite=True)
    assert is_dataset(tmp_path / "ds")


def test_an_unwritable_destination_fails_before_the_source_is_read(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(DatasetError, match=r"cannot write beside it .*choose a writable --out"):
        build(tmp_path / "file" / "ds")


def read_only(folder: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`folder` made read-only: its mode (0o555), and, where that does not bind this process (root
    writes into any folder, as in CI), its refusals as the kernel gives them to other users: no folder
    made inside it, and `os.access` saying it is not writable."""
    folder.chmod(0o555)
    if not os.access(folder, os.W_OK):
        return
    inside, make, access = folder.resolve(), Path.mkdir, os.access

    def mkdir(path: Path, *args: Any, **kwargs: Any) -> None:
        if path.resolve().parent == inside:
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))
        make(path, *args, **kwargs)

    def writable(path: Any, mode: int, *args: Any, **kwargs: Any) -> bool:
        refused = Path(path).resolve() == inside and mode & os.W_OK
        return not refused and access(path, mode, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", mkdir)
    monkeypatch.setattr(os, "access", writable)


def test_a_read_only_parent_fails_before_the_source_is_read(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    parent = tmp_path / "ro"
    parent.mkdir()
    read_only(parent, monkeypatch)
    try:
        with pytest.raises(DatasetError, match=r"ds: cannot write beside it in .*ro \(Permission denied\)"):
            build(parent / "ds")
    finally:
        parent.chmod(0o755)
    assert list(parent.iterdir()) == []


def test_a_read_only_dataset_is_not_replaced_and_nothing_is_left_beside_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = fake_dataset(tmp_path / "ds")
    read_only(out, monkeypatch)
    try:
        with pytest.raises(DatasetError, match=r"ds: not writable, so it cannot be replaced"):
            build(out, overwrite=True)
    finally:
        out.chmod(0o755)
    assert is_dataset(out) and sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_temporary_folders_of_dead_processes_are_removed_and_live_ones_kept(tmp_path: Path) -> None:
    dead, alive = dead_pid(), os.getppid()
    stale = tmp_path / f".hw.tmp-{dead}"
    (stale / "data").mkdir(parents=True)
    (stale / "data" / "episode_000000.parquet").write_bytes(b"half a shard")
    running = tmp_path / f".hw.tmp-{alive}"
    running.mkdir()
    other = tmp_path / f".hw2.tmp-{dead}"  # another --out's folder
    other.mkdir()
    assert remove_stale(tmp_path / "hw") == [stale]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([running.name, other.name])


def test_scratch_folders_of_dead_processes_go_when_the_next_is_made(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    dead = tmp_path / f"karnet-ray-{dead_pid()}-ab12"  # a Ray worker killed mid-drive
    (dead / "data" / "train").mkdir(parents=True)
    kept = [tmp_path / f"karnet-ray-{os.getppid()}-cd34", tmp_path / f"karnet-upload-{dead_pid()}-ef56"]
    for folder in kept:
        folder.mkdir()
    made = scratch_folder("karnet-ray-")
    assert made.parent == tmp_path and made.name.startswith(f"karnet-ray-{os.getpid()}-")
    assert not dead.exists() and all(folder.is_dir() for folder in kept)  # alive, or another prefix
    assert remove_abandoned(tmp_path, "karnet-upload-") == [kept[1]]


def test_the_next_build_cleans_what_a_killed_build_left(tmp_path: Path) -> None:
    stale = tmp_path / f".hw.tmp-{dead_pid()}"
    (stale / "meta").mkdir(parents=True)
    with pytest.raises(AssertionError, match="source was read"):
        build(tmp_path / "hw")
    assert list(tmp_path.iterdir()) == []  # the stale folder and this build's own one are gone


def test_a_dataset_caught_mid_replacement_is_restored(tmp_path: Path) -> None:
    old = fake_dataset(tmp_path / f".hw.old-{dead_pid()}")
    remove_stale(tmp_path / "hw")
    assert is_dataset(tmp_path / "hw") and not old.exists()
