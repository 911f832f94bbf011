"""`karnet dataset upgrade DIR --out NEW`: a dataset of an older format converted to the current one.

Format 2.1 (from 2.0) stores `command` as int64 with its names (a ClassLabel, like `action_class`) and
lists shape, names and unit of every column in info.json: each shard is read (its sha256 checked against
the old manifest), cast and written again at the same path, the rows unchanged. Format 2 (from 1) stores the image as `struct<bytes, path>` with the Hugging Face features in each shard's schema
metadata, names the split `validation` (was `val`) and groups shards by split (`data/{split}/`). The
rows are otherwise the same, so the conversion reads each format-1 shard (its sha256 checked against the
old manifest), divides it by split into shards written as a build writes them (`frame_rows.write_table`),
writes the meta files through their records and computes the manifest and version id afresh. Like a
build, it happens in a temporary folder renamed into place when whole, `--out` claimed first
(build.destination); the old dataset is only read.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from karnet_data import FORMAT_VERSION
from karnet_data.build.destination import building
from karnet_data.errors import DatasetError, writing
from karnet_data.format import integrity
from karnet_data.format.dataset import format_major
from karnet_data.format.images import image_value
from karnet_data.format.metadata import (
    DatasetInfo,
    EpisodeRow,
    Episodes,
    Manifest,
    Provenance,
    Stats,
    write_meta,
)
from karnet_data.format.schema import (
    EPISODES_PATH,
    IMAGE_TYPE,
    INFO_PATH,
    MANIFEST_PATH,
    PROVENANCE_PATH,
    SPLIT_ALIASES,
    SPLITS,
    STATS_PATH,
    frame_schema,
    schema_table,
    shard_path,
)
from karnet_data.format.shards import ShardConfig
from karnet_data.lineage.commit import write_card_and_manifest
from karnet_data.lineage.manifest import recipe_id
from karnet_data.stages.frame_rows import write_table

T = TypeVar("T")


@dataclass(frozen=True)
class UpgradeResult:
    path: Path
    version_id: str
    old_version_id: str
    frames: int


def upgrade_dataset(old: Path, out: Path, *, overwrite: bool = False) -> UpgradeResult:
    """Convert the format-1 or 2.0 dataset `old` into `out` (the current format); `old` is left untouched."""
    data = _read_json(old, INFO_PATH)
    version = data.get("format_version")
    from_one = format_major(version) == 1
    if not from_one and version != "2.0":
        raise DatasetError(
            f"{old}: format version {version!r}; `karnet dataset upgrade` converts format 1 and 2.0 "
            f"datasets to {FORMAT_VERSION}"
            + (", and this one needs no upgrade" if version == FORMAT_VERSION else "")
        )
    info = DatasetInfo.parse(data, old / INFO_PATH)
    manifest = Manifest.parse(_read_json(old, MANIFEST_PATH), old / MANIFEST_PATH)
    integrity.check_manifest(old, manifest, info.shards, (INFO_PATH, EPISODES_PATH))
    with building(out, overwrite=overwrite, inputs=[old]) as (tmp, claim), writing(out, within=tmp):
        provenance = Provenance.parse(_read_json(old, PROVENANCE_PATH), old / PROVENANCE_PATH)
        config = ShardConfig(**_recorded_shard_config(provenance))
        rows = enumerate(_episode_rows(old))
        upgrade = _upgrade_episode if from_one else _recast_episode
        episodes = Episodes(tuple(upgrade(old, manifest, row, i, tmp, config) for i, row in rows))
        stats = Stats.parse(_read_json(old, STATS_PATH), old / STATS_PATH)
        written = _write_meta(old, tmp, info, stats, provenance, episodes)
        claim.commit(tmp)
    return UpgradeResult(out, written.version_id, manifest.version_id, info.frames)


def _read_json(root: Path, relpath: str) -> dict[str, Any]:
    path = integrity.inside(root, relpath)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(f"{path}: unreadable ({err}); is {root} a karnet dataset?") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object; is {root} a karnet dataset?")
    return data


def _recorded_shard_config(provenance: Provenance) -> dict[str, Any]:
    """The shard settings the old build recorded (row groups, compression), so the layout is kept."""
    recorded = (provenance.config or {}).get("shards", {})
    return dict(recorded) if isinstance(recorded, dict) else {}


def _episode_rows(old: Path) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = pq.read_table(integrity.inside(old, EPISODES_PATH)).to_pylist()
    return rows


def _new_split(name: str) -> str:
    return SPLIT_ALIASES.get(name, name)


def upgrade_table(table: pa.Table) -> pa.Table:
    """A format-1 shard's rows in the format-2 schema: image bytes into the struct, `val` renamed."""
    images = [image_value(b) for b in table["image"].to_pylist()]
    splits = pc.replace_substring_regex(table["split"], "^val$", "validation")
    table = table.set_column(table.schema.get_field_index("split"), "split", splits)
    table = table.set_column(table.schema.get_field_index("image"), "image", pa.array(images, IMAGE_TYPE))
    schema = frame_schema(table.column_names)  # without the columns the format gained after the build
    return table.select(schema.names).cast(schema)


def _upgrade_episode(
    old: Path, manifest: Manifest, row: dict[str, Any], index: int, tmp: Path, config: ShardConfig
) -> EpisodeRow:
    """The episode's format-1 shard divided into one shard per split it has frames in; its new row."""
    table = upgrade_table(integrity.read_shard(old, manifest, str(row["shard"]), set()).table)
    present = set(table["split"].to_pylist())
    splits = [s for s in SPLITS if s in present]
    targets = [shard_path(s, int(row["episode_index"])) for s in splits]
    schema = frame_schema(table.column_names)
    for split, relpath in zip(splits, targets, strict=True):
        write_table(table.filter(pc.equal(table["split"], split)), tmp / relpath, config, schema)
    kept = {k: v for k, v in row.items() if k != "shard" and not k.startswith("frames_")}
    frames = {
        f"frames_{_new_split(k[len('frames_') :])}": v for k, v in row.items() if k.startswith("frames_")
    }
    return EpisodeRow.parse({**kept, **frames, "shards": targets}, old / EPISODES_PATH, index)


def _recast_episode(
    old: Path, manifest: Manifest, row: dict[str, Any], index: int, tmp: Path, config: ShardConfig
) -> EpisodeRow:
    """A format-2.0 episode's shards in the current schema, at the same paths; its row as it was."""
    for relpath in row["shards"]:
        table = integrity.read_shard(old, manifest, str(relpath), set()).table
        schema = frame_schema(table.column_names)
        write_table(table.select(schema.names).cast(schema), tmp / relpath, config, schema)
    return EpisodeRow.parse(row, old / EPISODES_PATH, index)


def _renamed(counts: Mapping[str, T]) -> dict[str, T]:
    return {_new_split(k): v for k, v in counts.items()}


def _recorded(value: T | None, key: str, old: Path) -> T:
    if value is None:
        raise DatasetError(f"{old / PROVENANCE_PATH}: missing key '{key}'; rebuild the dataset")
    return value


def _write_meta(
    old: Path, tmp: Path, info: DatasetInfo, stats: Stats, provenance: Provenance, episodes: Episodes
) -> Manifest:
    """The current format's meta files: the recipe id afresh (it hashes the format), the splits renamed
    (format 1's `val`), the column table of this format."""
    recipe = recipe_id(
        _recorded(provenance.config, "config", old),
        _recorded(provenance.source, "source", old),
        _recorded(provenance.versions, "versions", old),
    )
    provenance = dataclasses.replace(provenance, format_version=FORMAT_VERSION, recipe_id=recipe)
    info = dataclasses.replace(
        info,
        format_version=FORMAT_VERSION,
        recipe_id=recipe,
        shards=tuple(s for e in episodes.rows for s in e.shards),
        splits=_renamed(info.splits),
        class_histogram=_renamed(info.class_histogram),
        schema=schema_table(),
    )
    write_meta(tmp, stats, info, provenance, episodes)
    return write_card_and_manifest(tmp)
