"""The meta files as typed records, read (`parse`) and written (`to_json`, `write_meta`) only here.

info.json is a `DatasetInfo`, stats.json `Stats`, provenance.json `Provenance`, manifest.json `Manifest`,
and meta/episodes.parquet `Episodes` (an `EpisodeRow` per episode). A build, an upgrade and a refresh write
them through `write_meta` alone: JSON as `config.canonical_json` (sorted keys, indent 2), so the bytes,
and with them the version id, depend on the values only. Parsing names the file and the key of a missing
or mistyped value. What is only passed through (the schema and class tables, counts, EKF totals, the
recorded source and config) stays JSON inside the records. An optional field left None is absent from
the file: the pipeline writes them all, hand-made test datasets leave some out.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import pyarrow as pa
import pyarrow.parquet as pq

from karnet_data.config import canonical_json
from karnet_data.errors import DatasetError
from karnet_data.files import write_atomically, write_text_atomically
from karnet_data.format.schema import (
    EPISODE_SCHEMA,
    EPISODES_PATH,
    INFO_PATH,
    MANIFEST_PATH,
    PROVENANCE_PATH,
    SPLITS,
    STATS_PATH,
)
from karnet_data.format.shards import column

JsonObject = dict[str, Any]  # a JSON object passed through as read


class _Fields:
    """Typed access to one JSON object of `path`; `prefix` names where it sits (`image.`)."""

    def __init__(self, data: Any, path: Path, prefix: str = "") -> None:
        if not isinstance(data, dict):
            raise DatasetError(
                f"{path}: {prefix.rstrip('.') or 'the file'} is not a JSON object; rebuild the dataset"
            )
        self.data: dict[str, Any] = data
        self.path = path
        self.prefix = prefix

    def _get(self, key: str, kinds: tuple[type, ...], what: str, optional: bool) -> Any:
        if key not in self.data:
            if optional:
                return None
            raise DatasetError(f"{self.path}: missing key '{self.prefix}{key}'; rebuild the dataset")
        value = self.data[key]
        if value is None and optional:
            return None
        if isinstance(value, bool) or not isinstance(value, kinds):
            raise DatasetError(
                f"{self.path}: key '{self.prefix}{key}' is {value!r}, expected {what}; rebuild the dataset"
            )
        return value

    def text(self, key: str) -> str:
        return str(self._get(key, (str,), "a string", optional=False))

    def optional_text(self, key: str) -> str | None:
        value = self._get(key, (str,), "a string", optional=True)
        return None if value is None else str(value)

    def integer(self, key: str) -> int:
        return int(self._get(key, (int,), "an integer", optional=False))

    # numbers are kept as read (an int stays an int), so a record writes back the bytes it was read from
    def number(self, key: str) -> float:
        value: float = self._get(key, (int, float), "a number", optional=False)
        return value

    def optional_number(self, key: str) -> float | None:
        value: float | None = self._get(key, (int, float), "a number", optional=True)
        return value

    def array(self, key: str) -> list[Any]:
        return list(self._get(key, (list,), "a list", optional=False))

    def texts(self, key: str) -> tuple[str, ...]:
        return tuple(str(v) for v in self.array(key))

    def optional_array(self, key: str) -> list[Any] | None:
        value = self._get(key, (list,), "a list", optional=True)
        return None if value is None else list(value)

    def optional_object(self, key: str) -> JsonObject | None:
        value = self._get(key, (dict,), "an object", optional=True)
        return None if value is None else dict(value)

    def child(self, key: str) -> _Fields:
        return _Fields(
            self._get(key, (dict,), "an object", optional=False), self.path, f"{self.prefix}{key}."
        )


def _present(data: JsonObject) -> JsonObject:
    """`data` without its None values: an optional field left None is absent from the file."""
    return {key: value for key, value in data.items() if value is not None}


@dataclass(frozen=True, kw_only=True)
class ImageInfo:
    height: int
    width: int
    channels: int
    codec: str
    resize: str | None = None  # absent from hand-made test datasets

    @staticmethod
    def parse(f: _Fields) -> ImageInfo:
        return ImageInfo(
            height=f.integer("height"),
            width=f.integer("width"),
            channels=f.integer("channels"),
            codec=f.text("codec"),
            resize=f.optional_text("resize"),
        )

    def to_json(self) -> JsonObject:
        image = {"height": self.height, "width": self.width, "channels": self.channels, "codec": self.codec}
        return _present({**image, "resize": self.resize})


@dataclass(frozen=True, kw_only=True)
class SplitInfo:
    episodes: int
    frames: int

    def to_json(self) -> JsonObject:
        return {"episodes": self.episodes, "frames": self.frames}


@dataclass(frozen=True, kw_only=True)
class DatasetInfo:
    """meta/info.json: what the dataset holds, for readers that must not open the shards."""

    PATH: ClassVar[str] = INFO_PATH
    format_version: str
    episodes: int
    frames: int
    shards: tuple[str, ...]
    fps: float
    image: ImageInfo
    splits: Mapping[str, SplitInfo]
    class_histogram: Mapping[str, tuple[int, ...]]
    source: str | None = None  # the source's name
    recipe_id: str | None = None
    split_method: str | None = None
    schema: list[JsonObject] | None = None  # the frame columns as a table (`schema.schema_table`)
    class_table: list[JsonObject] | None = None  # `stages.actions.class_table`
    dropped: dict[str, int] | None = None  # frames dropped per reason, over the episodes
    null: dict[str, int] | None = None  # frames with a null optional signal, per signal
    repairs: dict[str, int] | None = None  # stamp repairs and skips
    ekf: JsonObject | None = None  # the EKF's figures pooled over the episodes

    @staticmethod
    def parse(data: Any, path: Path) -> DatasetInfo:
        f = _Fields(data, path)
        splits, histogram = f.child("splits"), f.child("class_histogram")
        return DatasetInfo(
            format_version=f.text("format_version"),
            episodes=f.integer("episodes"),
            frames=f.integer("frames"),
            shards=f.texts("shards"),
            fps=f.number("fps"),
            image=ImageInfo.parse(f.child("image")),
            splits={
                s: SplitInfo(episodes=c.integer("episodes"), frames=c.integer("frames"))
                for s, c in ((s, splits.child(s)) for s in splits.data)
            },
            class_histogram={s: tuple(int(n) for n in histogram.array(s)) for s in histogram.data},
            source=f.optional_text("source"),
            recipe_id=f.optional_text("recipe_id"),
            split_method=f.optional_text("split_method"),
            schema=f.optional_array("schema"),
            class_table=f.optional_array("class_table"),
            dropped=f.optional_object("dropped"),
            null=f.optional_object("null"),
            repairs=f.optional_object("repairs"),
            ekf=f.optional_object("ekf"),
        )

    def to_json(self) -> JsonObject:
        return _present(
            {
                "format_version": self.format_version,
                "source": self.source,
                "recipe_id": self.recipe_id,
                "episodes": self.episodes,
                "frames": self.frames,
                "shards": list(self.shards),
                "fps": self.fps,
                "image": self.image.to_json(),
                "schema": self.schema,
                "split_method": self.split_method,
                "splits": {s: c.to_json() for s, c in self.splits.items()},
                "class_table": self.class_table,
                "class_histogram": {s: list(h) for s, h in self.class_histogram.items()},
                "dropped": self.dropped,
                "null": self.null,
                "repairs": self.repairs,
                "ekf": self.ekf,
            }
        )


@dataclass(frozen=True, kw_only=True)
class ColumnStats:
    """One column's train-split moments in stats.json; all but `count` are None for an empty split."""

    count: int
    mean: float | None
    std: float | None
    min: float | None
    max: float | None

    @staticmethod
    def parse(data: Any, path: Path, column: str) -> ColumnStats:
        f = _Fields(data, path, f"columns.{column}.")
        return ColumnStats(
            count=f.integer("count"),
            mean=f.optional_number("mean"),
            std=f.optional_number("std"),
            min=f.optional_number("min"),
            max=f.optional_number("max"),
        )

    def to_json(self) -> JsonObject:
        return {"count": self.count, "mean": self.mean, "std": self.std, "min": self.min, "max": self.max}


@dataclass(frozen=True, kw_only=True)
class Stats:
    """meta/stats.json: the moments of the scalar columns (`name[i]` for list entries) over a split."""

    PATH: ClassVar[str] = STATS_PATH
    split: str  # "train": models normalise with the statistics of what they train on
    columns: Mapping[str, ColumnStats]

    @staticmethod
    def parse(data: Any, path: Path) -> Stats:
        f = _Fields(data, path)
        columns = f.child("columns")
        return Stats(
            split=f.text("split"),
            columns={name: ColumnStats.parse(value, path, name) for name, value in columns.data.items()},
        )

    def to_json(self) -> JsonObject:
        return {"split": self.split, "columns": {name: c.to_json() for name, c in self.columns.items()}}


@dataclass(frozen=True, kw_only=True)
class Provenance:
    """meta/provenance.json: the recipe (source description, config, library versions) and its id."""

    PATH: ClassVar[str] = PROVENANCE_PATH
    recipe_id: str
    format_version: str | None = None  # the pipeline writes all four; hand-made datasets need not
    source: JsonObject | None = None  # the source's `describe()` with its name
    config: JsonObject | None = None  # the IngestConfig as `config.to_dict`
    versions: dict[str, str] | None = None  # `lineage.manifest.library_versions`

    @staticmethod
    def parse(data: Any, path: Path) -> Provenance:
        f = _Fields(data, path)
        versions = f.optional_object("versions")
        return Provenance(
            recipe_id=f.text("recipe_id"),
            format_version=f.optional_text("format_version"),
            source=f.optional_object("source"),
            config=f.optional_object("config"),
            versions=None if versions is None else {str(k): str(v) for k, v in versions.items()},
        )

    def to_json(self) -> JsonObject:
        recipe = {"source": self.source, "config": self.config, "versions": self.versions}
        return _present({"format_version": self.format_version, "recipe_id": self.recipe_id, **recipe})


@dataclass(frozen=True, kw_only=True)
class FileEntry:
    path: str
    size: int
    sha256: str

    def to_json(self) -> JsonObject:
        """As written in manifest.json (and hashed into the version id)."""
        return {"path": self.path, "size": self.size, "sha256": self.sha256}


@dataclass(frozen=True, kw_only=True)
class Manifest:
    """meta/manifest.json: every file with its size and sha256, and the version id of the content."""

    PATH: ClassVar[str] = MANIFEST_PATH
    version_id: str
    files: tuple[FileEntry, ...]
    format_version: str | None = None

    @staticmethod
    def parse(data: Any, path: Path) -> Manifest:
        f = _Fields(data, path)
        entries = [_Fields(e, path, f"files[{i}].") for i, e in enumerate(f.array("files"))]
        return Manifest(
            version_id=f.text("version_id"),
            files=tuple(
                FileEntry(path=e.text("path"), size=e.integer("size"), sha256=e.text("sha256"))
                for e in entries
            ),
            format_version=f.optional_text("format_version"),
        )

    def to_json(self) -> JsonObject:
        files = [e.to_json() for e in self.files]
        return _present(
            {"format_version": self.format_version, "version_id": self.version_id, "files": files}
        )


@dataclass(frozen=True, kw_only=True)
class EpisodeRow:
    """One row of meta/episodes.parquet (EPISODE_SCHEMA): an episode's shards, counts and EKF figures."""

    episode_id: str
    episode_index: int
    shards: tuple[str, ...]  # one per split the episode has frames in
    frames: int
    camera_frames: int
    t_start_ns: int
    t_end_ns: int
    camera_stamp_source: str
    split_frames: Mapping[str, int]  # the columns frames_{split}
    source_files: tuple[str, ...]  # own names, never paths (records.SourceFile)
    source_sha256: tuple[str, ...]
    dropped: str  # canonical JSON text of the open-ended counts
    notes: str
    ekf_position_rmse_m: float | None  # against simulator truth: None for real drives
    ekf_speed_rmse_mps: float | None
    ekf_fix_residual_rms_m: float
    gnss_gaps: int
    ekf_origin_lat_deg: float
    ekf_origin_lon_deg: float
    ekf_origin_alt_m: float

    @staticmethod
    def parse(row: Any, path: Path, index: int) -> EpisodeRow:
        f = _Fields(row, path, f"rows[{index}].")
        return EpisodeRow(
            episode_id=f.text("episode_id"),
            episode_index=f.integer("episode_index"),
            shards=f.texts("shards"),
            frames=f.integer("frames"),
            camera_frames=f.integer("camera_frames"),
            t_start_ns=f.integer("t_start_ns"),
            t_end_ns=f.integer("t_end_ns"),
            camera_stamp_source=f.text("camera_stamp_source"),
            split_frames={s: f.integer(f"frames_{s}") for s in SPLITS},
            source_files=f.texts("source_files"),
            source_sha256=f.texts("source_sha256"),
            dropped=f.text("dropped"),
            notes=f.text("notes"),
            ekf_position_rmse_m=f.optional_number("ekf_position_rmse_m"),
            ekf_speed_rmse_mps=f.optional_number("ekf_speed_rmse_mps"),
            ekf_fix_residual_rms_m=f.number("ekf_fix_residual_rms_m"),
            gnss_gaps=f.integer("gnss_gaps"),
            ekf_origin_lat_deg=f.number("ekf_origin_lat_deg"),
            ekf_origin_lon_deg=f.number("ekf_origin_lon_deg"),
            ekf_origin_alt_m=f.number("ekf_origin_alt_m"),
        )

    def to_row(self) -> JsonObject:
        """The row's values by EPISODE_SCHEMA's column names."""
        return {
            "episode_id": self.episode_id,
            "episode_index": self.episode_index,
            "shards": list(self.shards),
            "frames": self.frames,
            "camera_frames": self.camera_frames,
            "t_start_ns": self.t_start_ns,
            "t_end_ns": self.t_end_ns,
            "camera_stamp_source": self.camera_stamp_source,
            **{f"frames_{s}": self.split_frames[s] for s in SPLITS},
            "source_files": list(self.source_files),
            "source_sha256": list(self.source_sha256),
            "dropped": self.dropped,
            "notes": self.notes,
            "ekf_position_rmse_m": self.ekf_position_rmse_m,
            "ekf_speed_rmse_mps": self.ekf_speed_rmse_mps,
            "ekf_fix_residual_rms_m": self.ekf_fix_residual_rms_m,
            "gnss_gaps": self.gnss_gaps,
            "ekf_origin_lat_deg": self.ekf_origin_lat_deg,
            "ekf_origin_lon_deg": self.ekf_origin_lon_deg,
            "ekf_origin_alt_m": self.ekf_origin_alt_m,
        }


@dataclass(frozen=True)
class Episodes:
    """meta/episodes.parquet: one row per episode, in episode order."""

    PATH: ClassVar[str] = EPISODES_PATH
    rows: tuple[EpisodeRow, ...]

    @staticmethod
    def parse(table: pa.Table, path: Path) -> Episodes:
        return Episodes(tuple(EpisodeRow.parse(row, path, i) for i, row in enumerate(table.to_pylist())))

    def to_table(self) -> pa.Table:
        # column by column from buffers: Table.from_pylist would import pandas (~0.7 s CPU) for this table
        rows = [row.to_row() for row in self.rows]
        columns = [column(f.type, [row[f.name] for row in rows]) for f in EPISODE_SCHEMA]
        return pa.Table.from_arrays(columns, schema=EPISODE_SCHEMA)


@dataclass(frozen=True)
class ContentMeta:
    """The meta files the version id covers beside the shards: what the card is rendered from."""

    info: DatasetInfo
    stats: Stats
    provenance: Provenance
    episodes: Episodes


MetaRecord = DatasetInfo | Stats | Provenance | Manifest | Episodes


def write_meta(root: Path, *records: MetaRecord) -> None:
    """Write each record to its meta file under `root`: canonical JSON, or Parquet for the episodes.

    Each file is written whole or not at all (`files.write_atomically`): a full disk while a refresh
    rewrites the manifest of a dataset must not leave it truncated."""
    for record in records:
        path = root / record.PATH
        if isinstance(record, Episodes):
            write_atomically(path, _parquet_writer(record.to_table()))
        else:
            write_text_atomically(path, canonical_json(record.to_json()))


def _parquet_writer(table: pa.Table) -> Callable[[Path], None]:
    return lambda path: pq.write_table(table, path, compression="zstd")
