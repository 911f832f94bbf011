"""Open a dataset written by the pipeline, in a folder or on object storage: meta files (typed), shards.

The meta files are parsed into their records (format/metadata.py) when a dataset is opened: info.json,
stats.json, manifest.json and provenance.json (the recipe, whose recorded source and config a rebuild
turns back into configs); meta/episodes.parquet when asked for. Opening checks the manifest cheaply and
reading a shard checks its sha256 the first time (format/integrity.py), so no command reads a damaged
dataset without saying which file is damaged.

Files are read through a `Store` (format/store.py): a local folder, or a URL such as `s3://bucket/ds`.
On an object store the manifest is the commit point (an upload writes it last, build/publish.py), so a
remote dataset is opened manifest first: a prefix without one is not a dataset.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import pyarrow as pa
import pyarrow.parquet as pq

from karnet_data import FORMAT_VERSION
from karnet_data.errors import DatasetError
from karnet_data.format import integrity
from karnet_data.format.metadata import (
    ColumnStats,
    ContentMeta,
    DatasetInfo,
    EpisodeRow,
    Episodes,
    JsonObject,
    Manifest,
    Provenance,
    Stats,
)
from karnet_data.format.schema import (
    EPISODES_PATH,
    INFO_PATH,
    MANIFEST_PATH,
    PROVENANCE_PATH,
    STATS_PATH,
)
from karnet_data.format.store import Store, open_store

# info.json keys that `Dataset.summary` reports.
SUMMARY_KEYS = (
    "format_version", "source", "episodes", "frames", "fps", "split_method",
    "splits", "class_histogram", "dropped", "ekf",
)  # fmt: skip


@dataclass(frozen=True)
class Dataset:
    store: Store  # where its files are read: a local folder or a URL
    info: DatasetInfo
    stats: Stats
    manifest: Manifest
    recipe: Provenance  # provenance.json: source description, config, library versions
    # shards whose sha256 this process has checked (read_shard); a worker's copy starts from the parent's
    verified: set[str] = field(default_factory=set, compare=False, repr=False)

    @property
    def root(self) -> Path:
        """The local folder; a dataset on object storage has none (commands that write into it refuse)."""
        if self.store.local is None:
            raise DatasetError(
                f"{self.where}: a dataset on object storage, and this needs a local folder; copy it to a "
                "local folder first, or pass a local --out where the command has one"
            )
        return self.store.local

    @property
    def where(self) -> str:
        """The dataset as messages name it: the folder as given, or the URL (without credentials)."""
        return self.store.where

    @property
    def location(self) -> str:
        """What a run records as its data: the absolute folder, or the URL."""
        return self.store.location

    def show(self, relpath: str) -> str:
        """A file of the dataset as messages name it (`DIR/data/train/shard-00000.parquet`)."""
        return self.store.show(relpath)

    @property
    def version_id(self) -> str:
        return self.manifest.version_id

    @property
    def recipe_id(self) -> str:
        return self.recipe.recipe_id

    @property
    def provenance(self) -> JsonObject:
        """provenance.json as written, for what quotes the recipe whole (run reports, MCAP metadata)."""
        return self.recipe.to_json()

    def shard_paths(self) -> list[Path]:
        return [self.root / name for name in self.info.shards]

    def read_shard(self, relpath: str, columns: Sequence[str] | None = None) -> integrity.Shard:
        """A shard (`data/shard-00000.parquet`), its sha256 checked on the first read in this process."""
        return integrity.read_shard(self.store, self.manifest, relpath, self.verified, columns)

    def episodes(self) -> pa.Table:
        """meta/episodes.parquet as a table (`episode_rows` for typed rows)."""
        return _read_episodes(self.store)

    def episode_rows(self) -> tuple[EpisodeRow, ...]:
        """meta/episodes.parquet as typed rows, in episode order."""
        return Episodes.parse(self.episodes(), message_path(self.store, EPISODES_PATH)).rows

    def episode(self, episode_id: str) -> EpisodeRow:
        """The row of `episode_id`; a DatasetError lists some of the ids there are."""
        rows = self.episode_rows()
        found = next((row for row in rows if row.episode_id == episode_id), None)
        if found is not None:
            return found
        known = ", ".join(r.episode_id for r in rows[:5]) + (", ..." if len(rows) > 5 else "")
        raise DatasetError(
            f"{self.root}: no episode {episode_id!r} (its episodes: {known}); "
            f"list them with `karnet dataset info {self.root}`"
        )

    def summary(self) -> dict[str, Any]:
        """What `karnet dataset info` shows and reports quote: ids, sizes, splits, classes, EKF error."""
        info = self.info.to_json()
        return {
            "path": self.where,
            "version_id": self.version_id,
            "recipe_id": self.recipe_id,
            **{key: info.get(key) for key in SUMMARY_KEYS},
        }

    def column_stats(self, column: str) -> ColumnStats:
        """Train-split statistics of one scalar column (`ekf_corrected[2]` for list entries)."""
        stats = self.stats.columns.get(column)
        if stats is None:
            raise DatasetError(f"{message_path(self.store, STATS_PATH)}: no statistics for column {column!r}")
        return stats


def message_path(store: Store, relpath: str) -> Path:
    """A file of the dataset as the metadata parsers take it, only to name it in their messages: the
    local file, or a remote one's URL (a str: a Path would turn `s3://b` into `s3:/b`)."""
    if store.local is not None:
        return store.local / relpath
    return cast(Path, store.show(relpath))


def _read_episodes(store: Store) -> pa.Table:
    integrity.inside_store(store, EPISODES_PATH)
    path = store.show(EPISODES_PATH)
    if not store.is_file(EPISODES_PATH):
        raise DatasetError(
            f"{path}: missing; the dataset is incomplete, rebuild it with `karnet dataset rebuild`"
        )
    try:
        return pq.read_table(pa.BufferReader(store.read_bytes(EPISODES_PATH)))
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(f"{path}: unreadable ({err}); run `karnet dataset verify {store.where}`") from None


def _read_json(store: Store, relpath: str) -> dict[str, Any]:
    integrity.inside_store(store, relpath)
    path = store.show(relpath)
    if not store.is_file(relpath):
        # on object storage a missing manifest is what an interrupted upload leaves
        why = ": an upload that did not finish, or none" if store.remote and relpath == MANIFEST_PATH else ""
        raise DatasetError(
            f"{store.where}: not a karnet dataset ({relpath} is missing{why}); {_build_hint(store)}"
        )
    try:
        data = json.loads(store.read_bytes(relpath))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path}: unreadable JSON ({err}); rebuild the dataset") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object; rebuild the dataset")
    return data


RECORDING_SUFFIXES = (".bag", ".mcap", ".db3")  # what `karnet ingest udacity | rosbag` reads


def _build_hint(store: Store) -> str:
    """How to get a dataset from what is at `store`: an ingest that would not be refused there (one
    into a file, a folder of recordings or any non-empty folder would be)."""
    root = store.local
    if root is None or not root.exists() or (root.is_dir() and not any(root.iterdir())):
        return f"build one with `karnet ingest highway --out {store.where}`"
    if _recordings(root):
        return (
            f"a recording: build a dataset from it with `karnet ingest udacity {root} --out NEW_DIR` "
            f"(other cars' bags: `karnet ingest rosbag {root} --topics MAP.toml --out NEW_DIR`)"
        )
    return "pass the folder that `karnet ingest` wrote (it holds meta/info.json)"


def _recordings(root: Path) -> bool:
    """A bag or MCAP file, a ROS2 bag folder, or a folder with such files at its top."""
    if root.is_file():
        return root.suffix in RECORDING_SUFFIXES
    if (root / "metadata.yaml").is_file():
        return True
    return any(p.suffix in RECORDING_SUFFIXES or (p / "metadata.yaml").is_file() for p in root.iterdir())


def format_major(version: object) -> int | None:
    """The major number of a `format_version` string ("2.0" -> 2); None when it is not one."""
    try:
        return int(str(version).split(".")[0])
    except ValueError:
        return None


def check_format_version(root: Path | str, version: object) -> None:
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


def read_content_meta(path: Path | str | Store) -> ContentMeta:
    """info, stats, provenance and episodes as written, manifest or not (a build writes it after them)."""
    store = open_store(path)
    return ContentMeta(
        info=DatasetInfo.parse(_read_json(store, INFO_PATH), message_path(store, INFO_PATH)),
        stats=Stats.parse(_read_json(store, STATS_PATH), message_path(store, STATS_PATH)),
        provenance=Provenance.parse(_read_json(store, PROVENANCE_PATH), message_path(store, PROVENANCE_PATH)),
        episodes=Episodes.parse(_read_episodes(store), message_path(store, EPISODES_PATH)),
    )


def open_dataset(path: Path | str | Store, *, check: bool = True) -> Dataset:
    """Read a dataset's meta files; raise DatasetError naming what is missing and how to fix it.

    `path`: a folder, or a URL pyarrow's file systems read (`s3://bucket/prefix`, format/store.py).
    check: every file the manifest lists is present, inside the dataset and of its size, the meta
    files hash to their recorded sha256, and the ids agree with the contents (the version id is the
    hash of the manifest's list; the shards hold the episodes and frames the episode table says:
    `integrity.agreement_lines`). Only `karnet dataset verify` and a rebuild (whose purpose is to
    replace a damaged dataset) open without it.
    """
    store = open_store(path)
    if store.local is not None and not store.local.is_dir():
        what = "not a folder" if store.local.exists() else "no such dataset folder"
        raise DatasetError(f"{store.local}: {what}; {_build_hint(store)}")
    # on object storage the manifest, written last, says whether the upload finished: read it first
    manifest_data = _read_json(store, MANIFEST_PATH) if store.remote else None
    info_data = _read_json(store, INFO_PATH)
    check_format_version(
        store.local if store.local is not None else store.where, info_data.get("format_version")
    )
    info = DatasetInfo.parse(info_data, message_path(store, INFO_PATH))
    stats = _read_json(store, STATS_PATH)
    manifest = Manifest.parse(
        manifest_data if manifest_data is not None else _read_json(store, MANIFEST_PATH),
        message_path(store, MANIFEST_PATH),
    )
    provenance = _read_json(store, PROVENANCE_PATH)
    if check:
        meta = (INFO_PATH, STATS_PATH, MANIFEST_PATH, PROVENANCE_PATH, EPISODES_PATH)
        integrity.check_manifest(store, manifest, info.shards, meta)
        rows = Episodes.parse(_read_episodes(store), message_path(store, EPISODES_PATH)).rows
        if problems := integrity.agreement_lines(store, manifest, info, rows):  # ids bound to contents
            raise integrity.problem(store, problems[0])  # the first; `karnet dataset verify` lists them all
    # parsed once the manifest has vouched for them: a changed file is named as changed, not as malformed
    return Dataset(
        store=store,
        info=info,
        stats=Stats.parse(stats, message_path(store, STATS_PATH)),
        manifest=manifest,
        recipe=Provenance.parse(provenance, message_path(store, PROVENANCE_PATH)),
    )
