"""Dataset versions: the manifest, the version id, the recipe id, and verification.

- The version id is the sha256 of the canonical manifest of the content files (data/ and meta/, sorted
  paths with sizes and sha256). The data card and MCAP files are derived views: they are listed with
  their digests so `verify` checks them, but they do not change the version id.
- The recipe id hashes what goes into a build (config, source description with source digests, tool
  and library versions); it is known before the build starts.
"""

from __future__ import annotations

import importlib.metadata
import platform
from dataclasses import replace
from pathlib import Path
from typing import Any

from karnet_data import FORMAT_VERSION, __version__
from karnet_data.config import digest
from karnet_data.format.integrity import file_lines, version_id_of
from karnet_data.format.metadata import FileEntry, Manifest
from karnet_data.format.schema import MANIFEST_PATH, is_derived
from karnet_data.format.store import Store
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


def build_manifest(root: Path, exclude_derived: bool = False) -> Manifest:
    files = [file_entry(root, rel) for rel in list_files(root) if not (exclude_derived and is_derived(rel))]
    return Manifest(format_version=FORMAT_VERSION, version_id=version_id_of(files), files=tuple(files))


def with_derived(root: Path, content: Manifest) -> Manifest:
    """`content` (a manifest of the content files) plus entries for the derived files now present."""
    derived = [file_entry(root, rel) for rel in list_files(root) if is_derived(rel)]
    return replace(content, files=tuple(sorted([*content.files, *derived], key=lambda f: f.path)))


def verify(root: Path | Store, manifest: Manifest) -> list[str]:
    """Problems of the files against the manifest, one line each naming the file (every file re-hashed,
    `integrity.file_lines`), and of the version id; empty when the dataset matches its manifest.
    `karnet dataset verify` checks more (`integrity.verify_lines`).

    `root`: a folder, or the Store of a dataset on object storage (read through it, one listing).
    """
    problems = file_lines(root, manifest)
    if version_id_of(manifest.files) != manifest.version_id:
        problems.append(f"{MANIFEST_PATH}: version_id does not match the files it lists")
    return problems
