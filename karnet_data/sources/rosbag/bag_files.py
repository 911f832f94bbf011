"""Finding bags on disk and grouping them into drives.

Inputs (files and folders) expand into bag paths, with an unfinished `.bag.active` recording or a
non-bag file refused by name. Each bag is scanned from its index for its span and message count,
with the size and sha256 of its file(s). Files become drives by folder, and within a folder by
time: bags sorted by start time join the current drive while they start no later than `join_gap_s`
after its end (overlap or adjacency); a longer pause starts a new drive. A drive's id is the stem
of its first bag's own name (never a parent folder's name), made unique with a digest of the drive's
content where two drives share a stem: where the bags lie never changes an id.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from karnet_data.errors import SourceError
from karnet_data.records import SourceFile, sha256_file
from karnet_data.sources.rosbag.bag_reader import open_reader

ROS2_SUFFIXES = (".mcap", ".db3")


@dataclass(frozen=True, kw_only=True)
class BagFile:
    """One bag (a ROS1 file, a ROS2 folder or storage file) with its span from the index."""

    path: str  # where the bag lies on this machine: for reading only, never recorded
    start_ns: int
    end_ns: int
    message_count: int
    files: tuple[SourceFile, ...]  # the file itself; for a ROS2 folder, metadata.yaml and storage files

    @property
    def name(self) -> str:
        """The bag's own name: its file name, or its folder's name for a ROS2 bag folder."""
        return Path(self.path).name


def find_bag_paths(inputs: Sequence[Path]) -> list[Path]:
    """Expand files and folders into bag paths, sorted; bad paths are a SourceError naming them."""
    if not inputs:
        raise SourceError("no input given; pass one or more .bag files, ROS2 bag folders or folders of bags")
    found: dict[Path, Path] = {}  # one entry per file however its path is spelt (relative, absolute)
    for path in inputs:
        for bag in _expand(path):
            found.setdefault(bag.resolve(), bag)
    return sorted(found.values(), key=lambda p: (str(p.resolve().parent), p.name))


def _expand(path: Path) -> list[Path]:
    if not path.exists():
        raise SourceError(f"{path} does not exist; pass a .bag file, a ROS2 bag folder or a folder of bags")
    if path.name.endswith(".bag.active"):
        raise SourceError(
            f"{path} is an unfinished recording (.bag.active, no index): reindex it with "
            f"`rosbag reindex {path}`, rename it to end in .bag, and retry; or leave it out"
        )
    if path.is_file():
        if path.suffix == ".bag" or path.suffix in ROS2_SUFFIXES:
            return [path]
        raise SourceError(f"{path} is not a bag (.bag, .mcap, .db3 or a ROS2 bag folder)")
    if not path.is_dir():  # reading a FIFO would block for ever, a device never ends
        raise SourceError(
            f"{path} is neither a file nor a folder (a device, FIFO or socket); pass a .bag file, a ROS2 "
            "bag folder or a folder of bags"
        )
    if (path / "metadata.yaml").is_file():
        return [path]
    bags = [p for p in _walk(path)]
    if not bags:
        raise SourceError(f"{path}: no .bag, .mcap or ROS2 bag folder found in this folder")
    return bags


def _walk(folder: Path) -> Iterator[Path]:
    for child in sorted(folder.iterdir()):
        if child.is_dir():
            yield from ([child] if (child / "metadata.yaml").is_file() else _walk(child))
        elif child.name.endswith(".bag.active"):
            yield from _expand(child)  # raises: an unfinished recording would silently shorten a drive
        elif not child.is_file():  # a FIFO, device or socket among the bags: never opened
            continue
        elif child.suffix == ".bag" or (child.suffix in ROS2_SUFFIXES and not _in_ros2_dir(child)):
            yield child


def _in_ros2_dir(path: Path) -> bool:
    return (path.parent / "metadata.yaml").is_file()


def scan_bag(path: Path, *, digest: bool = True) -> BagFile:
    """Span and message count from the bag's index (cheap), plus size and sha256 of the file(s).

    The files are hashed on a thread while the index is read (hashlib releases the GIL)."""
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    with ThreadPoolExecutor(1, thread_name_prefix="sha256") as hashing:
        digests = [hashing.submit(sha256_file, f) if digest else None for f in files]
        reader = open_reader(path)
        try:
            start, end, count = reader.start_time, reader.end_time, reader.message_count
        finally:
            reader.close()
        shas = ["" if d is None else d.result() for d in digests]
    return BagFile(
        path=str(path),
        start_ns=start if count else 0,
        end_ns=end if count else 0,
        message_count=count,
        files=tuple(
            SourceFile(
                name=f.relative_to(path.parent).as_posix(),  # the bag's own name (and folder), no parent
                sha256=sha,
                size=f.stat().st_size,
            )
            for f, sha in zip(files, shas, strict=True)
        ),
    )


def group_drives(bags: Sequence[BagFile], join_gap_s: float) -> list[list[BagFile]]:
    """Bags by folder, then by time: a bag joins while it starts <= join_gap_s after the end."""
    by_folder: dict[str, list[BagFile]] = {}
    for bag in bags:
        by_folder.setdefault(str(Path(bag.path).resolve().parent), []).append(bag)
    gap_ns = round(join_gap_s * 1e9)
    groups: list[list[BagFile]] = []
    for folder in sorted(by_folder):
        current: list[BagFile] = []
        end_ns = 0
        for bag in sorted(by_folder[folder], key=lambda b: (b.start_ns, b.name)):
            if current and bag.start_ns > end_ns + gap_ns:
                groups.append(current)
                current = []
            end_ns = max(end_ns, bag.end_ns) if current else bag.end_ns
            current.append(bag)
        groups.append(current)
    return groups


def drive_ids(groups: Sequence[Sequence[BagFile]]) -> list[str]:
    """The stem of each drive's first bag name (sorted), unique with a content digest if needed.

    Only the bags' own names and bytes count, so copying bags elsewhere or naming them by another
    path keeps every id (the parent folder's name once made `..-sample` of `../sample.bag`).
    """
    bases = [_safe_id(_stem(min(b.name for b in g))) for g in groups]
    ids: list[str] = []
    for name, group in zip(bases, groups, strict=True):
        if bases.count(name) > 1:
            shas = sorted(f.sha256 for b in group for f in b.files)
            name += "-" + hashlib.sha256(",".join(shas).encode()).hexdigest()[:8]
        while name in ids:  # the same bytes twice (copies of one bag): number the copies in order
            name += "-copy"
        ids.append(name)
    return ids


def _stem(name: str) -> str:
    suffix = Path(name).suffix
    return name.removesuffix(suffix) if suffix else name


def _safe_id(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "drive"
