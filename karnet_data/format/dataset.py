"""Open a dataset folder written by the pipeline: its meta files (typed), shards and version.

info.json and manifest.json are parsed into records (format/metadata.py); stats.json is read a column at
a time (`column_stats`); provenance.json is the recipe, kept as recorded JSON for the rebuild to turn back
into configs. Opening checks the manifest cheaply and reading a shard checks its sha256 the first time
(format/integrity.py), so no command reads a damaged dataset without saying which file is damaged.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from karnet_data import FORMAT_VERSION
from karnet_data.errors import DatasetError
from karnet_data.format import integrity
from karnet_data.format.metadata import ColumnStats, DatasetInfo, Manifest
from karnet_data.format.schema import (
    EPISODES_PATH,
    INFO_PATH,
    MANIFEST_PATH,
    PROVENANCE_PATH,
    STATS_PATH,
)

# info.json keys that `Dataset.summary` reports.
SUMMARY_KEYS = (
    "format_version", "source", "episodes", "frames", "fps", "split_method",
    "splits", "class_histogram", "dropped", "ekf",
)  # fmt: skip


@dataclass(frozen=True)
class Dataset:
    root: Path
    info: DatasetInfo
    stats: dict[str, Any]  # stats.json as read; typed per column by `column_stats`
    manifest: Manifest
    provenance: dict[str, Any]  # the recipe: source description, config dicts, library versions
    # shards whose sha256 this process has checked (read_shard); a worker's copy starts from the parent's
    verified: set[str] = field(default_factory=set, compare=False, repr=False)

    @property
    def version_id(self) -> str:
        return self.manifest.version_id

    @property
    def recipe_id(self) -> str:
        return str(self.provenance["recipe_id"])

    def shard_paths(self) -> list[Path]:
        return [self.root / name for name in self.info.shards]

    def read_shard(self, relpath: str, columns: Sequence[str] | None = None) -> integrity.Shard:
        """A shard (`data/shard-00000.parquet`), its sha256 checked on the first read in this process."""
        return integrity.read_shard(self.root, self.manifest, relpath, self.verified, columns)

    def episodes(self) -> pa.Table:
        path = integrity.inside(self.root, EPISODES_PATH)
        if not path.is_file():
            raise DatasetError(
                f"{path}: missing; the dataset is incomplete, rebuild it with `karnet dataset rebuild`"
            )
        try:
            return pq.read_table(path)
        except (pa.ArrowException, OSError) as err:
            raise DatasetError(
                f"{path}: unreadable ({err}); run `karnet dataset verify {self.root}`"
            ) from None

    def summary(self) -> dict[str, Any]:
        """What `karnet dataset info` shows and reports quote: ids, sizes, splits, classes, EKF error."""
        return {
            "path": str(self.root),
            "version_id": self.version_id,
            "recipe_id": self.recipe_id,
            **{key: self.info.raw[key] for key in SUMMARY_KEYS},
        }

    def column_stats(self, column: str) -> ColumnStats:
        """Train-split statistics of one scalar column (`ekf_corrected[2]` for list entries)."""
        path = self.root / STATS_PATH
        try:
            data = self.stats["columns"][column]
        except (KeyError, TypeError):
            raise DatasetError(f"{path}: no statistics for column {column!r}") from None
        return ColumnStats.parse(data, path, column)


def _read_json(path: Path, root: Path) -> dict[str, Any]:
    integrity.inside(root, path.relative_to(root).as_posix())
    if not path.is_file():
        raise DatasetError(
            f"{root}: not a karnet dataset ({path.relative_to(root)} is missing); "
            f"build one with `karnet ingest highway --out {root}`"
        )
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path}: unreadable JSON ({err}); rebuild the dataset") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object; rebuild the dataset")
    return data


def format_major(version: object) -> int | None:
    """The major number of a `format_version` string ("2.0" -> 2); None when it is not one."""
    try:
        return int(str(version).split(".")[0])
    except ValueError:
        return None


def check_format_version(root: Path, version: object) -> None:
    """Refuse a dataset of another major format version, naming what to do about it."""
    major, ours = format_major(version), format_major(FORMAT_VERSION)
    if major == ours:
        return
    if major is not None and ours is not None and major > ours:
        raise DatasetError(
            f"{root}: format version {version}, newer than the {FORMAT_VERSION} this karnet reads; "
            "upgrade karnet (`pip install -U karnet`)"
        )
    raise DatasetError(
        f"{root}: format version {version!r}, this karnet reads {FORMAT_VERSION}; convert it with "
        f"`karnet dataset upgrade {root} --out NEW`"
    )


def open_dataset(path: Path | str, *, check: bool = True) -> Dataset:
    """Read a dataset's meta files; raise DatasetError naming what is missing and how to fix it.

    check: every file the manifest lists is present, inside the dataset and of its size, and the meta
    files hash to their recorded sha256. Only `karnet dataset verify` and a rebuild (whose purpose is to
    replace a damaged dataset) open without it.
    """
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(
            f"{root}: no such dataset folder; build one with `karnet ingest highway --out {root}`"
        )
    info = _read_json(root / INFO_PATH, root)
    check_format_version(root, info.get("format_version"))
    ds = Dataset(
        root=root,
        info=DatasetInfo.parse(info, root / INFO_PATH),
        stats=_read_json(root / STATS_PATH, root),
        manifest=Manifest.parse(_read_json(root / MANIFEST_PATH, root), root / MANIFEST_PATH),
        provenance=_read_json(root / PROVENANCE_PATH, root),
    )
    if check:
        meta = (INFO_PATH, STATS_PATH, MANIFEST_PATH, PROVENANCE_PATH, EPISODES_PATH)
        integrity.check_manifest(root, ds.manifest, ds.info.shards, meta)
    return ds
