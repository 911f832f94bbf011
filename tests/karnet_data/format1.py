"""A format-1 dataset written from a format-2 one: what karnet 0.1 built, for the upgrade tests.

Format 1 kept the image as raw `binary`, named the split `val`, and put one shard per episode straight
under `data/` (`data/shard-{i:05d}.parquet`); otherwise the rows are the same.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from karnet_data.config import canonical_json
from karnet_data.format.schema import FRAME_FIELDS, FRAME_SCHEMA, SPLITS
from karnet_data.lineage.manifest import build_manifest

_V1_TYPES = {"image": pa.binary(), "action_class": pa.int8()}
V1_SCHEMA = pa.schema(
    [f.with_type(_V1_TYPES[f.name]) if f.name in _V1_TYPES else f for f in FRAME_FIELDS],
    metadata={"karnet.format_version": "1.0"},
)
OLD = {"validation": "val"}


def _old(counts: dict[str, Any]) -> dict[str, Any]:
    return {OLD.get(k, k): v for k, v in counts.items()}


def _shard(tables: list[pa.Table]) -> pa.Table:
    table = pa.concat_tables(tables)
    table = table.set_column(
        FRAME_SCHEMA.get_field_index("image"), "image", pc.struct_field(table["image"], "bytes")
    )
    split = pc.replace_substring_regex(table["split"], "^validation$", "val")
    return table.set_column(FRAME_SCHEMA.get_field_index("split"), "split", split).cast(V1_SCHEMA)


def write_format1(new: Path, out: Path) -> Path:
    """`new` (format 2) rewritten as format 1 in `out`; returns `out`."""
    (out / "data").mkdir(parents=True)
    shutil.copytree(new / "meta", out / "meta")
    (out / "meta" / "manifest.json").unlink()
    episodes = pq.read_table(new / "meta/episodes.parquet").to_pylist()
    rows = []
    for e in episodes:
        name = f"data/shard-{e['episode_index']:05d}.parquet"
        table = _shard([pq.read_table(new / s) for s in e["shards"]])
        pq.write_table(table, out / name, row_group_size=256, compression="zstd", compression_level=3)
        row = {k: v for k, v in e.items() if k != "shards" and not k.startswith("frames_")}
        rows.append({**row, "shard": name, **{f"frames_{OLD.get(s, s)}": e[f"frames_{s}"] for s in SPLITS}})
    pq.write_table(pa.Table.from_pylist(rows), out / "meta/episodes.parquet", compression="zstd")
    info = json.loads((new / "meta/info.json").read_text())
    info = {
        **info,
        "format_version": "1.0",
        "shards": [r["shard"] for r in rows],
        "splits": _old(info["splits"]),
        "class_histogram": _old(info["class_histogram"]),
        "schema": [{"name": f.name, "type": str(f.type), "nullable": f.nullable} for f in V1_SCHEMA],
    }
    (out / "meta/info.json").write_text(canonical_json(info))
    provenance = json.loads((new / "meta/provenance.json").read_text())
    (out / "meta/provenance.json").write_text(canonical_json({**provenance, "format_version": "1.0"}))
    manifest = {**build_manifest(out).to_json(), "format_version": "1.0"}
    (out / "meta/manifest.json").write_text(canonical_json(manifest))
    return out
