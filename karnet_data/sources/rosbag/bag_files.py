"""Finding bags on disk and grouping them into drives.

Inputs (files and folders) expand into bag paths, with an unfinished `.bag.active` recording or a
non-bag file refused by name. Each bag is scanned from its index for its span and message count,
with the size and sha256 of its file(s). Files become drives by folder, and within a folder by
time: bags sorted by start time join the current drive while they start no later than `join_gap_s`
after its end (overlap or adjacency); a longer pause starts a new drive. Drive ids are
`FOLDER-STEM`, made unique with a hash of the folder where needed.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from karnet_data.errors import SourceError
from karnet_data.records import SourceFile, sha256_file
from karnet_data.sources.rosbag.bag_reader import open_reader

ROS2_SUFFIXES = (".mcap", ".db3")


@dataclass(frozen=True, kw_only=True)
class BagFile:
    """One bag (a ROS1 file, a ROS2 folder or storage file) with its span from the index."""

    path: str
    start_ns: int
    end_ns: int
    message_count: int
    files: tuple[SourceFile, ...]  # the file itself; for a ROS2 folder, metadata.yaml and storage files


def find_bag_paths(inputs: Sequence[Path]) -> list[Path]:
    """Expand files and folders into bag paths, sorted; bad paths are a SourceError naming them."""
    if not inputs:
        raise SourceError("no input given; pass one or more .bag files, ROS2 bag folders or folders of bags")
    found: list[Path] = []
    for path in inputs:
        found.extend(_expand(path))
    return sorted(set(found))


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
        elif child.suffix == ".bag" or (child.suffix in ROS2_SUFFIXES and not _in_ros2_dir(child)):
            yield child


def _in_ros2_dir(path: Path) -> bool:
    return (path.parent / "metadata.yaml").is_file()


def scan_bag(path: Path, *, digest: bool = True) -> BagFile:
    """Span and message count from the bag's index (cheap), plus size and sha256 of the file(s)."""
    reader = open_reader(path)
    try:
        start, end, count = reader.start_time, reader.end_time, reader.message_count
    finally:
        reader.close()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    return BagFile(
        path=str(path),
        start_ns=start if count else 0,
        end_ns=end if count else 0,
        message_count=count,
        files=tuple(
            SourceFile(path=str(f), sha256=sha256_file(f) if digest else "", size=f.stat().st_size)
            for f in files
        ),
    )


def group_drives(bags: Sequence[BagFile], join_gap_s: float) -> list[list[BagFile]]:
    """Bags by folder, then by time: a bag joins while it starts <= join_gap_s after the end."""
    by_folder: dict[str, list[BagFile]] = {}
    for bag in bags:
        by_folder.setdefault(str(Path(bag.path).parent), []).append(bag)
    gap_ns = round(join_gap_s * 1e9)
    groups: list[list[BagFile]] = []
    for folder in sorted(by_folder):
        current: list[BagFile] = []
        end_ns = 0
        for bag in sorted(by_folder[folder], key=lambda b: (b.start_ns, b.path)):
            if current and bag.start_ns > end_ns + gap_ns:
                groups.append(current)
                current = []
            end_ns = max(end_ns, bag.end_ns) if current else bag.end_ns
            current.append(bag)
        groups.append(current)
    return groups


def drive_ids(groups: Sequence[Sequence[BagFile]]) -> list[str]:
    """`FOLDER-STEM` per drive (the first bag name in sorted order), unique with a hash if needed."""

    def base(group: Sequence[BagFile]) -> str:
        first = min(Path(b.path) for b in group)
        stem = first.name.removesuffix(first.suffix) if first.suffix else first.name
        return _safe_id(f"{first.parent.name}-{stem}" if first.parent.name else stem)

    bases = [base(g) for g in groups]
    ids = []
    for name, group in zip(bases, groups, strict=True):
        if bases.count(name) > 1:
            name += "-" + hashlib.sha256(str(Path(group[0].path).parent).encode()).hexdigest()[:8]
        ids.append(name)
    return ids


def _safe_id(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "drive"
