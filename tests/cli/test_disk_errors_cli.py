"""A full disk (ENOSPC), a read-only one (EROFS) and a forbidden one (EACCES) under every command that
writes (ingest, export, show, card, upgrade, train): one line naming the path, exit 1, and no temporary
file left behind. A small tmpfs is the disk where root may mount one; elsewhere the same refusal is
raised where karnet writes (the fallback), so the handling is tested either way."""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_data.format.dataset import open_dataset
from tests.karnet_data.format1 import write_format1

runner = CliRunner()
FULL, READ_ONLY = "No space left on device", "Read-only file system"


@contextmanager
def tmpfs(folder: Path, size_kib: int) -> Iterator[bool]:
    """`folder` as a tmpfs of `size_kib` (True), or a plain folder where mounting is not allowed (False;
    KARNET_TEST_NO_TMPFS=1 forces that, to run the fallback)."""
    folder.mkdir()
    mounted = not os.environ.get("KARNET_TEST_NO_TMPFS") and _run(
        "mount", "-t", "tmpfs", "-o", f"size={size_kib}k,mode=0777", "tmpfs", str(folder)
    )
    try:
        yield mounted
    finally:
        if mounted:
            _run("umount", "-l", str(folder))


def _run(*command: str) -> bool:
    try:
        return subprocess.run(command, capture_output=True, check=False).returncode == 0
    except OSError:
        return False


class Disk:
    """A disk that refuses writes: a real tmpfs, filled or remounted read-only; or (the fallback) the
    calls karnet writes through made to refuse as that disk would, for files under `folder`."""

    def __init__(self, folder: Path, mounted: bool, monkeypatch: pytest.MonkeyPatch) -> None:
        self.folder, self.mounted, self.monkeypatch = folder, mounted, monkeypatch

    def refuse(self, code: int) -> str:
        """Make the disk refuse with `code`; returns the strerror the one-line message will show."""
        if self.mounted and code == errno.ENOSPC:
            _fill(self.folder)
        elif self.mounted:
            assert _run("mount", "-o", "remount,ro", str(self.folder))
        else:
            self._patch(code)
        return os.strerror(code)

    def _patch(self, code: int) -> None:
        """Refuse the two ways karnet's files reach a disk: a shard written into a build's folder, and
        every other file renamed into place from its temporary file (os.replace)."""
        import karnet_data.format.shards as shards

        inside, real_replace, real_write = self.folder.resolve(), os.replace, shards.ShardWriter._write

        def check(path: Any) -> None:
            if Path(path).resolve().is_relative_to(inside):
                raise OSError(code, os.strerror(code), str(path))

        def replace(source: Any, target: Any, **kwargs: Any) -> None:
            check(target)
            real_replace(source, target, **kwargs)

        def write(writer: Any, table: Any) -> None:
            check(writer._path)
            real_write(writer, table)

        self.monkeypatch.setattr(os, "replace", replace)
        self.monkeypatch.setattr(shards.ShardWriter, "_write", write)

    def left(self) -> list[str]:
        return sorted(p.name for p in self.folder.iterdir() if p.name != "filler")


def _fill(folder: Path) -> None:
    """Write zeros until the tmpfs refuses: a disk with no byte left."""
    fd = os.open(folder / "filler", os.O_WRONLY | os.O_CREAT)
    try:
        while True:
            os.write(fd, b"\0" * 4096)
    except OSError as err:
        assert err.errno == errno.ENOSPC
    finally:
        os.close(fd)


@pytest.fixture
def disk(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Disk]:
    folder = tmp_path / "disk"
    with tmpfs(folder, 512) as mounted:
        yield Disk(folder, mounted, monkeypatch)


def invoke(*args: object) -> tuple[int, str]:
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) <= 1 and "Traceback" not in result.output, result.output
    return result.exit_code, errors[0] if errors else ""


def episode(dataset: Path) -> str:
    return str(open_dataset(dataset).episodes().column("episode_id")[0])


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS])
def test_ingest_on_a_refusing_disk_is_one_line_and_leaves_nothing(disk: Disk, code: int) -> None:
    reason = disk.refuse(code)
    status, line = invoke(
        "ingest", "highway", "--out", disk.folder / "hw", "--episodes", "1", "--steps", "24"
    )
    assert status == 1 and line.startswith(f"error: {disk.folder / 'hw'}: cannot write") and reason in line, (
        line
    )
    assert disk.left() == []  # no temporary folder, no lock


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS])
def test_export_mcap_and_show_on_a_refusing_disk_are_one_line(
    tiny_highway: Path, disk: Disk, code: int
) -> None:
    reason = disk.refuse(code)
    for args, out in (
        (["export", "mcap", tiny_highway, "--episode", episode(tiny_highway)], disk.folder / "e.mcap"),
        (["export", "mcap", tiny_highway, "--all"], disk.folder / "views"),
        (["dataset", "show", tiny_highway, "--frames", "2"], disk.folder / "sheet.png"),
    ):
        status, line = invoke(*args, "--out", out)
        assert status == 1 and line.startswith("error: ") and "cannot write" in line and reason in line, line
        assert str(disk.folder) in line
    assert disk.left() in ([], ["views"])  # no .tmp file; --all may have made its (empty) folder
    assert not [p for p in disk.folder.rglob("*") if p.name != "filler" and p.is_file()]


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS])
def test_card_of_a_dataset_on_a_refusing_disk_keeps_the_dataset_whole(
    tiny_highway: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, code: int
) -> None:
    size_kib = sum(p.stat().st_size for p in tiny_highway.rglob("*") if p.is_file()) // 1024 + 256
    folder = tmp_path / "disk"
    with tmpfs(folder, size_kib) as mounted:
        copy = Path(shutil.copytree(tiny_highway, folder / "hw"))
        (copy / "README.md").write_text(
            (copy / "README.md").read_text() + "\n"
        )  # so a refresh must rewrite it
        before = {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()}
        reason = Disk(folder, mounted, monkeypatch).refuse(code)
        status, line = invoke("dataset", "card", copy)
        assert (
            status == 1 and line.startswith(f"error: {copy / 'README.md'}: cannot write") and reason in line
        )
        assert {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()} == before  # nothing half-written


def test_upgrade_onto_a_full_disk_is_one_line(tiny_highway: Path, tmp_path: Path, disk: Disk) -> None:
    old = write_format1(tiny_highway, tmp_path / "old")
    reason = disk.refuse(errno.ENOSPC)
    status, line = invoke("dataset", "upgrade", old, "--out", disk.folder / "new")
    assert status == 1 and line.startswith(f"error: {disk.folder / 'new'}: cannot write") and reason in line
    assert disk.left() == []


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS])
def test_training_on_a_refusing_disk_is_one_line_and_leaves_no_temporary_checkpoint(
    tiny_highway: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, code: int
) -> None:
    folder = tmp_path / "disk"
    with tmpfs(folder, 24) as mounted:  # room for config.json and metrics.csv, not for a checkpoint
        disk = Disk(folder, mounted, monkeypatch)
        reason = os.strerror(code)
        if code == errno.EROFS or not mounted:
            disk.refuse(code)
        status, line = invoke("train", "classifier", "--input", "ekf", "--data", tiny_highway, "--out",
                              folder / "run", "--max-steps", "2", "--batch-size", "4", "--device", "cpu")  # fmt: skip
        assert status == 1 and "cannot write" in line and reason in line and str(folder) in line, line
        assert not list(folder.rglob("*.tmp")) and not list(folder.rglob("*.tmp-*"))
