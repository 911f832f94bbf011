"""What an export may replace: only a file karnet wrote as that kind of export, and only when asked.

`karnet export mcap --out FILE --overwrite` once replaced any file, the bag being exported from
included. An existing file at an export's path is now refused without `overwrite`, and with it unless
it is karnet's own: an MCAP file (its magic) holding karnet's metadata record, or a PNG contact sheet
whose text chunk says karnet drew it. Neither test reads more than the file's header and index, and a
path that is no regular file (a folder, a device, a FIFO whose read would block) is never karnet's.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Callable
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader

from karnet_data import __version__
from karnet_data.errors import DatasetError

MCAP_MAGIC = b"\x89MCAP0\r\n"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SHEET_SOFTWARE = "karnet"  # the PNG `Software` text of a contact sheet starts with this
PNG_TEXT = {"Software": f"{SHEET_SOFTWARE} {__version__}", "Source": "karnet dataset show"}
_PNG_HEAD_BYTES = 1 << 16  # matplotlib writes its text chunks right after the header


def refuse_existing(paths: list[Path], overwrite: bool, ours: Callable[[Path], bool], what: str) -> None:
    """Refuse, before anything is written, any existing path without `overwrite`, and with it any that
    `ours` does not recognise as karnet's `what`."""
    existing = [p for p in paths if os.path.lexists(p)]
    if existing and not overwrite:
        more = f" and {len(existing) - 1} more" if len(existing) > 1 else ""
        raise DatasetError(f"{existing[0]}{more}: already exists; pass --overwrite to replace it")
    for path in existing:
        if not ours(path):
            raise DatasetError(
                f"{path}: exists and is not {what} karnet wrote; --overwrite replaces only karnet's own "
                "exports: choose another --out (or move the file away)"
            )


def mcap_with_metadata(name: str) -> Callable[[Path], bool]:
    """A test for an MCAP file that holds a metadata record called `name` (karnet's exports do)."""

    def ours(path: Path) -> bool:
        if not path.is_file():
            return False
        try:
            with path.open("rb") as stream:
                if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                    return False
                stream.seek(0)
                return any(m.name == name for m in make_reader(stream).iter_metadata())
        except (OSError, McapError, struct.error, ValueError):  # cut short or damaged: not ours to judge
            return False

    return ours


def karnet_sheet(path: Path) -> bool:
    """A PNG whose `Software` text chunk names karnet (`PNG_TEXT`, written by `dataset show`)."""
    if not path.is_file():
        return False
    try:
        with path.open("rb") as stream:
            head = stream.read(_PNG_HEAD_BYTES)
    except OSError:
        return False
    return head.startswith(PNG_MAGIC) and _png_software(head).startswith(SHEET_SOFTWARE)


def _png_software(head: bytes) -> str:
    """The `Software` tEXt chunk among the chunks in `head` ("" when there is none)."""
    pos = len(PNG_MAGIC)
    while pos + 8 <= len(head):
        (length,), kind = struct.unpack_from(">I", head, pos), head[pos + 4 : pos + 8]
        data = head[pos + 8 : pos + 8 + length]
        if kind == b"tEXt" and data.startswith(b"Software\x00"):
            return data.split(b"\x00", 1)[1].decode("latin-1")
        if kind == b"IDAT":  # the text chunks karnet writes come before the image data
            return ""
        pos += 12 + length
    return ""
