"""A disk's refusal as one line (errors.writing): which errors are a refused write, what the line names,
and that a permission error on a file read (a bag), not written, is left to its reader."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest

from karnet_data.errors import WriteError, write_error, writing
from karnet_data.files import write_text_atomically


@pytest.mark.parametrize(
    ("err", "reason"),
    [
        (OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "/d/x"), "No space left on device"),
        (OSError(errno.EROFS, os.strerror(errno.EROFS)), "Read-only file system"),
        (OSError("Error writing bytes to file. Detail: [errno 28] No space left on device"), "No space left"),
        (RuntimeError("file write failed: [errno 122] Disk quota exceeded"), "Disk quota exceeded"),
    ],
)
def test_a_refused_write_is_one_line_naming_the_path(err: BaseException, reason: str) -> None:
    converted = write_error(err, Path("/d/ds"))
    assert isinstance(converted, WriteError) and str(converted).startswith(f"/d/ds: cannot write ({reason}")
    assert "\n" not in str(converted)


def test_other_errors_pass_unchanged() -> None:
    assert write_error(OSError(errno.EIO, "I/O error")) is None
    assert write_error(RuntimeError("a bug")) is None
    with pytest.raises(KeyError), writing("/d"):
        raise KeyError("not ours")


def test_a_permission_error_outside_what_is_written_is_a_read(tmp_path: Path) -> None:
    read = PermissionError(errno.EACCES, os.strerror(errno.EACCES), "/elsewhere/a.bag")
    assert write_error(read, tmp_path / "ds", within=tmp_path) is None
    written = PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(tmp_path / ".ds.tmp-1" / "x"))
    assert "Permission denied" in str(write_error(written, tmp_path / "ds", within=tmp_path))


def test_a_file_written_atomically_is_whole_or_absent(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = write_text_atomically(tmp_path / "card.md", "old")

    def full(source: object, target: object) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(target))

    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(WriteError, match=r"card\.md: cannot write \(No space left on device\)"):
        write_text_atomically(target, "new")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["card.md"]
