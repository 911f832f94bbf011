"""Rerun a dataset's recorded recipe (the derived views, card and manifest, are lineage/commit.py's).

The recipe is meta/provenance.json: the source rebuilt from its description through the table of sources
(`sources.registry`), and the `IngestConfig` from its recorded dict. Recorded source files are found by
name and sha256 under `--sources DIR` or next to the dataset (`locate.py`) before anything is built. The
same sources, config and library versions give the same version id; library versions that differ from
the recorded ones are reported, since they alone can change bytes.
"""

from __future__ import annotations

import logging
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from karnet_data import FORMAT_VERSION
from karnet_data.build.locate import locate_sources
from karnet_data.build.pipeline import Progress, build_dataset
from karnet_data.errors import DatasetError
from karnet_data.format.dataset import Dataset, open_dataset
from karnet_data.format.metadata import FileEntry, Provenance
from karnet_data.format.schema import PROVENANCE_PATH, is_derived
from karnet_data.lineage.commit import content_changes
from karnet_data.lineage.diff import Change, compare_files, open_comparable
from karnet_data.lineage.manifest import library_versions, recipe_id
from karnet_data.sources.base import Source
from karnet_data.sources.registry import get_source
from karnet_data.stages.recipe import IngestConfig, recorded_config

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RebuildResult:
    recorded_version_id: str
    rebuilt_version_id: str
    recorded_recipe_id: str
    rebuilt_recipe_id: str
    path: Path | None  # where the rebuild is kept; None when it was removed (--check)
    differing_files: list[Change]  # content files only: the card and MCAP files are derived
    warnings: list[str] = field(default_factory=list)
    provenance_edited: bool = False  # the recorded settings no longer hash to the recorded recipe id
    format_differs: bool = False  # built by a karnet with another FORMAT_VERSION
    versions_differ: bool = False

    @property
    def matches(self) -> bool:
        return self.recorded_version_id == self.rebuilt_version_id

    def reason(self) -> str:
        """Why the version ids differ, in one line; empty when they match."""
        if self.matches:
            return ""
        if self.provenance_edited:
            return (
                f"{PROVENANCE_PATH} was changed after the build: its settings no longer give its recipe id "
                f"{self.recorded_recipe_id[:12]}"
            )
        if self.format_differs:
            return (
                f"the dataset was written in another format version than this karnet's {FORMAT_VERSION}; "
                "convert it with `karnet dataset upgrade DIR --out NEW`"
            )
        if self.versions_differ:
            return "the installed library versions differ from the recorded ones"
        if self.recorded_recipe_id != self.rebuilt_recipe_id:
            return f"the recipe id differs ({self.recorded_recipe_id[:12]} -> {self.rebuilt_recipe_id[:12]})"
        return "same recipe and library versions but other bytes: the build is not deterministic; report it"


# --- the recorded recipe -------------------------------------------------------------------------


def recorded_recipe(ds: Dataset, located: dict[str, Path] | None = None) -> tuple[Source, IngestConfig]:
    """The source and config a dataset was built with, from meta/provenance.json.

    `located` ({sha256: path}, from `check_source_files`) says where the recorded source files are now.
    """
    where = str(ds.root / PROVENANCE_PATH)
    described = ds.recipe.source
    if described is None or "name" not in described:
        raise DatasetError(f"{where}: no recorded source (key 'source.name'); rebuild with `karnet ingest`")
    config = recorded_config(ds.recipe.config, f"{where}: config")
    return get_source(str(described["name"]), described, located or {}), config


def check_source_files(ds: Dataset, sources: Path | None = None) -> dict[str, Path]:
    """{sha256: path} of the recorded source files, found under `sources` or next to the dataset.

    Raises SourceError naming the first file that is missing or changed, and how to pass `--sources`.
    """
    return locate_sources(ds, sources)


def provenance_edited(provenance: Provenance) -> bool:
    """True when the recorded settings do not hash to the recorded recipe id."""
    config, source, versions = provenance.config, provenance.source, provenance.versions
    if config is None or source is None or versions is None:
        return True
    return bool(recipe_id(config, source, versions) != provenance.recipe_id)


def version_drift(recorded: dict[str, str]) -> list[str]:
    """One line per library whose installed version differs from the recorded one."""
    installed = library_versions()
    lines = []
    for name in sorted(set(recorded) | set(installed)):
        was, now = recorded.get(name, "absent"), installed.get(name, "absent")
        if was != now:
            lines.append(f"{name} {was} recorded, {now} installed")
    return lines


# --- rebuilding ----------------------------------------------------------------------------------


def _scratch(root: Path) -> Path:
    return root.resolve().parent / f".{root.resolve().name}.rebuild-{os.getpid()}"


def rebuild(
    root: Path,
    out: Path | None = None,
    *,
    workers: int = 1,
    overwrite: bool = False,
    progress: Progress | None = None,
    sources: Path | None = None,
) -> RebuildResult:
    """Rerun the recipe of `root` into `out`, or into a scratch folder removed afterwards (out=None).

    Source files are looked up under `sources` (recursively), else next to the dataset: never relative
    to the working directory.

    A check (out=None) first verifies `root` whole and refuses a damaged dataset: its manifest's version
    id no longer stands for its files, so an equal version id would prove nothing. A rebuild into `out`
    is how a damaged dataset is replaced, so it only warns.
    """
    if out is not None and out.resolve() == root.resolve():
        raise DatasetError(f"{out}: is the dataset being rebuilt; pass another --out (or --check)")
    ds = open_comparable(root) if out is None else open_dataset(root, check=False)
    drift = version_drift(ds.recipe.versions or {})
    warnings = [f"library version differs: {line}" for line in drift]
    if out is not None:
        warnings += _modified_warning(ds)
    located = check_source_files(ds, sources)
    source, config = recorded_recipe(ds, located)
    target = out if out is not None else _scratch(root)
    same_format = ds.recipe.format_version == FORMAT_VERSION
    log.info("rebuilding %s from its recorded %s source into %s", root, source.name, target)
    if out is None:
        shutil.rmtree(target, ignore_errors=True)
    try:
        result = build_dataset(
            source, config, target, workers=workers, overwrite=overwrite, progress=progress,
            inputs=[root, *located.values()],  # --out must not replace the dataset or its sources
        )  # fmt: skip
        rebuilt = open_dataset(target)
        differing = _content_diff(ds, rebuilt)
    finally:
        if out is None:
            shutil.rmtree(target, ignore_errors=True)
    return RebuildResult(
        recorded_version_id=ds.version_id,
        rebuilt_version_id=result.version_id,
        recorded_recipe_id=ds.recipe_id,
        rebuilt_recipe_id=result.recipe_id,
        path=out,
        differing_files=differing,
        warnings=warnings,
        provenance_edited=same_format and provenance_edited(ds.recipe),
        format_differs=not same_format,
        versions_differ=bool(drift),
    )


def _modified_warning(ds: Dataset) -> list[str]:
    modified = content_changes(ds)
    if not modified:
        return []
    names = ", ".join(c.key for c in modified[:5])
    return [f"{ds.root} no longer matches its manifest ({names}); the recipe is read as it is now"]


def _content_diff(recorded: Dataset, rebuilt: Dataset) -> list[Change]:
    def content(ds: Dataset) -> list[FileEntry]:
        return [f for f in ds.manifest.files if not is_derived(f.path)]

    return compare_files(content(recorded), content(rebuilt))
