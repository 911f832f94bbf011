"""Finding a dataset's recorded source files on this machine: by own name and sha256, never by path.

A dataset records each source file as its own name (`FOLDER/FILE` inside a ROS2 bag folder), sha256 and
size, so where the files lay at build time is not in the dataset at all. A rebuild looks for each under
`--sources DIR` (searched recursively) or, without it, next to the dataset: its parent folder and the
folders below it, `NEARBY_DEPTH` levels deep. Neither depends on the working directory. A file is taken
only when its bytes match the recorded sha256.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from karnet_data.errors import SourceError
from karnet_data.format.dataset import Dataset
from karnet_data.records import sha256_file

NEARBY_DEPTH = 3  # folders below the dataset's parent searched without --sources


@dataclass(frozen=True)
class RecordedFile:
    name: str  # the file's own name (SourceFile.name)
    sha256: str
    size: int | None  # None where only episodes.parquet names the file


def recorded_files(ds: Dataset) -> list[RecordedFile]:
    """Every source file that provenance.json or episodes.parquet names, one per sha256, by name."""
    found: dict[str, RecordedFile] = {}
    for f in (ds.recipe.source or {}).get("files", []):
        size = f.get("size")
        name = str(f.get("name", ""))
        found[str(f["sha256"])] = RecordedFile(
            name, str(f["sha256"]), int(size) if size is not None else None
        )
    for row in ds.episode_rows():
        for name, sha in zip(row.source_files, row.source_sha256, strict=True):
            found.setdefault(sha, RecordedFile(name, sha, None))
    return sorted(found.values(), key=lambda f: (f.name, f.sha256))


def locate_sources(ds: Dataset, sources: Path | None = None) -> dict[str, Path]:
    """{sha256: path} of every recorded source file; a SourceError names the first one not found."""
    files = recorded_files(ds)
    if not files:
        return {}
    if sources is not None and not sources.is_dir():
        raise SourceError(
            f"--sources {sources}: is not a folder; pass the folder that holds the source files"
        )
    here = ds.root.resolve()
    root, depth = (sources.resolve(), None) if sources is not None else (here.parent, NEARBY_DEPTH)
    by_name: dict[str, list[Path]] = {}
    for path in _walk(root, depth, skip=here):
        by_name.setdefault(path.name, []).append(path)
    return {f.sha256: _find(f, by_name.get(Path(f.name).name, []), ds, sources) for f in files}


def _find(file: RecordedFile, candidates: list[Path], ds: Dataset, sources: Path | None) -> Path:
    named = [p for p in candidates if _ends_with(p, file.name)]
    for path in named:
        if (file.size is None or path.stat().st_size == file.size) and sha256_file(path) == file.sha256:
            return path
    if named:
        raise SourceError(
            f"source file {named[0]} changed since {ds.root} was built (recorded sha256 {file.sha256[:12]}); "
            "restore the original to rebuild, or ingest the new file as a new dataset"
        )
    where = (
        f"under {sources}" if sources is not None else f"next to {ds.root} (in {ds.root.resolve().parent})"
    )
    raise SourceError(
        f"source file {file.name} (sha256 {file.sha256[:12]}) is missing: not found {where}; pass the "
        f"folder that holds it with `karnet dataset rebuild {ds.root} --sources DIR`"
    )


def _ends_with(path: Path, name: str) -> bool:
    parts = Path(name).parts
    return path.parts[-len(parts) :] == parts


def _walk(root: Path, depth: int | None, *, skip: Path) -> Iterator[Path]:
    """Files below `root`, at most `depth` folders down (None: all), leaving out the dataset itself."""
    base = len(root.parts)
    for folder, dirs, names in os.walk(root):
        here = Path(folder)
        dirs[:] = sorted(d for d in dirs if here / d != skip and not d.startswith("."))
        if depth is not None and len(here.parts) - base >= depth:
            dirs[:] = []
        yield from (here / n for n in sorted(names))
