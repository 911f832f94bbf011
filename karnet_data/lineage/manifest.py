"""Dataset versions: the manifest, the version id, the recipe id, and verification.

- The version id is the sha256 of the canonical manifest of the content files (data/ and meta/, sorted
  paths with sizes and sha256). The data card and MCAP files are derived views: they are listed with
  their digests so `verify` checks them, but they do not change the version id.
- The recipe id hashes what goes into a build (config, source description with source digests, tool
  and library versions); it is known before the build starts.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import platform
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from karnet_data import FORMAT_VERSION, __version__
from karnet_data.config import canonical_json, digest
from karnet_data.format.metadata import FileEntry, Manifest
from karnet_data.format.schema import MANIFEST_PATH, is_derived
from karnet_data.format.store import Store, open_store
from karnet_data.records import sha256_file

# Libraries whose versions can change the bytes written; recorded in provenance and the recipe id.
RECORDED_LIBRARIES = (
    "numpy",
    "pyarrow",
    "opencv-python-headless",
    "highway-env",
    "gymnasium",
    "pygame-ce",
    "pygame",
    "rosbags",
    "pymap3d",
    "filterpy",
    "mcap",
)


def library_versions() -> dict[str, str]:
    versions = {"python": platform.python_version(), "karnet": __version__}
    for name in RECORDED_LIBRARIES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return versions


def recipe_id(config: dict[str, Any], source: dict[str, Any], versions: dict[str, str]) -> str:
    return digest({"config": config, "source": source, "versions": versions, "format": FORMAT_VERSION})


def list_files(root: Path) -> list[str]:
    """Every file below `root` except the manifest itself, as sorted POSIX relative paths."""
    paths = (p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    return sorted(p for p in paths if p != MANIFEST_PATH)


def file_entry(root: Path, relpath: str) -> FileEntry:
    path = root / relpath
    return FileEntry(path=relpath, size=path.stat().st_size, sha256=sha256_file(path))


def version_id_of(files: Sequence[FileEntry]) -> str:
    content = [f.to_json() for f in sorted(files, key=lambda f: f.path) if not is_derived(f.path)]
    return hashlib.sha256(canonical_json(content).encode()).hexdigest()


def build_manifest(root: Path, exclude_derived: bool = False) -> Manifest:
    files = [file_entry(root, rel) for rel in list_files(root) if not (exclude_derived and is_derived(rel))]
    return Manifest(format_version=FORMAT_VERSION, version_id=version_id_of(files), files=tuple(files))


def with_derived(root: Path, content: Manifest) -> Manifest:
    """`content` (a manifest of the content files) plus entries for the derived files now present."""
    derived = [file_entry(root, rel) for rel in list_files(root) if is_derived(rel)]
    return replace(content, files=tuple(sorted([*content.files, *derived], key=lambda f: f.path)))


def verify(root: Path | Store, manifest: Manifest) -> list[str]:
    """Problems found, one line each naming the file; empty when the dataset matches its manifest.

    `root`: a folder, or the Store of a dataset on object storage (read through it, one listing).
    """
    store = open_store(root)
    problems: list[str] = []
    recorded = {f.path: f for f in manifest.files}
    sizes = {rel: size for rel, size in store.sizes().items() if rel != MANIFEST_PATH}
    for relpath, entry in sorted(recorded.items()):
        if relpath not in sizes:
            problems.append(f"{relpath}: missing")
            continue
        if sizes[relpath] != entry.size:
            problems.append(f"{relpath}: size {sizes[relpath]} != recorded {entry.size}")
        elif store.sha256(relpath) != entry.sha256:
            problems.append(f"{relpath}: sha256 differs from the manifest (the file was modified)")
    problems += [f"{relpath}: not in the manifest" for relpath in sorted(set(sizes) - set(recorded))]
    if version_id_of(list(recorded.values())) != manifest.version_id:
        problems.append(f"{MANIFEST_PATH}: version_id does not match the files it lists")
    return problems
