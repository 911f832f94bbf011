"""`karnet dataset upgrade DIR --out NEW`: a format-1 dataset converted to the current format (2).

Format 2 stores the image as `struct<bytes, path>` with the Hugging Face features in each shard's schema
metadata, names the split `validation` (was `val`) and groups shards by split (`data/{split}/`). The
rows are otherwise the same, so the conversion reads each format-1 shard (its sha256 checked against the
old manifest), rewrites it through the same ShardWriter as a build, rewrites the meta files and computes
the manifest and version id afresh. Like a build, it happens in a temporary folder renamed into place
when whole (build.destination); the old dataset is only read.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from karnet_data import FORMAT_VERSION
from karnet_data.build.destination import check_destination, remove_stale, replace, temp_folder
from karnet_data.build.placement import split_shard
from karnet_data.config import canonical_json
from karnet_data.errors import DatasetError
from karnet_data.format import integrity
from karnet_data.format.dataset import format_major
from karnet_data.format.images import image_value
from karnet_data.format.metadata import Manifest
from karnet_data.format.schema import (
    EPISODE_SCHEMA,
    EPISODES_PATH,
    FRAME_FIELDS,
    IMAGE_TYPE,
    INFO_PATH,
    MANIFEST_PATH,
    PROVENANCE_PATH,
    SPLIT_ALIASES,
    SPLITS,
    STATS_PATH,
    frame_schema,
    shard_path,
)
from karnet_data.format.shards import ShardConfig
from karnet_data.lineage.commit import write_card_and_manifest
from karnet_data.lineage.manifest import recipe_id

UPGRADABLE_MAJOR = 1


@dataclass(frozen=True)
class UpgradeResult:
    path: Path
    version_id: str
    old_version_id: str
    frames: int


def upgrade_dataset(old: Path, out: Path, *, overwrite: bool = False) -> UpgradeResult:
    """Convert the format-1 dataset `old` into `out` (format 2); `old` is left untouched."""
    info = _read_json(old, INFO_PATH)
    major = format_major(info.get("format_version"))
    if major != UPGRADABLE_MAJOR:
        raise DatasetError(
            f"{old}: format version {info.get('format_version')!r}; `karnet dataset upgrade` converts "
            f"format {UPGRADABLE_MAJOR} datasets to {FORMAT_VERSION}"
            + (", and this one needs no upgrade" if major == format_major(FORMAT_VERSION) else "")
        )
    manifest = Manifest.parse(_read_json(old, MANIFEST_PATH), old / MANIFEST_PATH)
    integrity.check_manifest(old, manifest, info["shards"], (INFO_PATH, EPISODES_PATH))
    target = check_destination(out, overwrite=overwrite, inputs=[old])
    remove_stale(target)
    tmp = temp_folder(target)
    try:
        config = ShardConfig(**_recorded_shard_config(old))
        episodes = [_upgrade_episode(old, manifest, row, tmp, config) for row in _episode_rows(old)]
        written = _write_meta(old, tmp, info, episodes)
        replace(tmp, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return UpgradeResult(out, str(written["version_id"]), manifest.version_id, int(info["frames"]))


def _read_json(root: Path, relpath: str) -> dict[str, Any]:
    path = integrity.inside(root, relpath)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(f"{path}: unreadable ({err}); is {root} a karnet dataset?") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object; is {root} a karnet dataset?")
    return data


def _recorded_shard_config(old: Path) -> dict[str, Any]:
    """The shard settings the old build recorded (row groups, compression), so the layout is kept."""
    recorded = _read_json(old, PROVENANCE_PATH).get("config", {}).get("shards", {})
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
    old: Path, manifest: Manifest, row: dict[str, Any], tmp: Path, config: ShardConfig
) -> dict[str, Any]:
    table = upgrade_table(integrity.read_shard(old, manifest, str(row["shard"]), set()).table)
    present = set(table["split"].to_pylist())
    splits = [s for s in SPLITS if s in present]
    targets = [shard_path(s, int(row["episode_index"])) for s in splits]
    split_shard(table, tmp, targets, splits, config)
    out = {k: v for k, v in row.items() if k != "shard" and not k.startswith("frames_")}
    frames = {
        f"frames_{_new_split(k[len('frames_') :])}": v for k, v in row.items() if k.startswith("frames_")
    }
    return {**out, **frames, "shards": targets}


def _renamed(counts: dict[str, Any]) -> dict[str, Any]:
    return {_new_split(k): v for k, v in counts.items()}


def _write_meta(old: Path, tmp: Path, info: dict[str, Any], episodes: list[dict[str, Any]]) -> dict[str, Any]:
    provenance = _read_json(old, PROVENANCE_PATH)
    provenance = {**provenance, "format_version": FORMAT_VERSION}
    provenance["recipe_id"] = recipe_id(provenance["config"], provenance["source"], provenance["versions"])
    info = {
        **info,
        "format_version": FORMAT_VERSION,
        "recipe_id": provenance["recipe_id"],
        "shards": [s for e in episodes for s in e["shards"]],
        "splits": _renamed(info["splits"]),
        "class_histogram": _renamed(info["class_histogram"]),
        "schema": [{"name": f.name, "type": str(f.type), "nullable": f.nullable} for f in FRAME_FIELDS],
    }
    stats = _read_json(old, STATS_PATH)
    table = pa.Table.from_pylist(episodes, schema=EPISODE_SCHEMA)
    (tmp / STATS_PATH).write_text(canonical_json(stats))
    (tmp / INFO_PATH).write_text(canonical_json(info))
    (tmp / PROVENANCE_PATH).write_text(canonical_json(provenance))
    pq.write_table(table, tmp / EPISODES_PATH, compression="zstd")
    return write_card_and_manifest(
        tmp, info=info, episodes=table.to_pylist(), stats=stats, provenance=provenance
    )
