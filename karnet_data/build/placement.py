"""Shards into their split folders, once every frame's split is known: `data/{split}/shard-{i}.parquet`.

Workers write each episode to `data/train/` (the provisional split). After `stages.drive.assign_splits`
an episode split by episode is moved whole to its split's folder (a rename); one cut into time blocks
is divided into one shard per split it has frames in, rows in order, through the same ShardWriter (so
the bytes depend only on the rows, as for a direct write). The folders are what `datasets` and the
card's `configs` read as the train / validation / test splits.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from karnet_data.format.schema import SPLITS, frame_schema, shard_path
from karnet_data.format.shards import ShardConfig, ShardWriter
from karnet_data.stages.drive import EpisodeSummary


def place_shards(summaries: list[EpisodeSummary], root: Path, config: ShardConfig) -> list[EpisodeSummary]:
    """Each episode's shard moved or divided into the split folders; summaries name the new shards."""
    return [_place(s, root, config) if s.frames > 0 else s for s in summaries]


def _place(summary: EpisodeSummary, root: Path, config: ShardConfig) -> EpisodeSummary:
    splits = [s for s in SPLITS if summary.split_frames[s] > 0]
    targets = [shard_path(s, summary.episode_index) for s in splits]
    if list(summary.shards) == targets:  # already one shard per split (process_drive placed=True)
        return summary
    (written,) = summary.shards
    source = root / written
    if len(splits) == 1:
        (root / targets[0]).parent.mkdir(parents=True, exist_ok=True)
        source.replace(root / targets[0])
    else:
        split_shard(pq.read_table(source), root, targets, splits, config)
        if written not in targets:
            source.unlink()
    return replace(summary, shards=tuple(targets))


def split_shard(
    table: pa.Table, root: Path, targets: list[str], splits: list[str], config: ShardConfig
) -> None:
    """Write the rows of each split of `table` (FRAME_SCHEMA, or the part `table` has) to its target (a temporary name first:
    a target may be the file `table` was read from)."""
    import pyarrow.compute as pc  # lazy: a build that writes placed shards never divides one

    for split, target in zip(splits, targets, strict=True):
        path = root / target
        path.parent.mkdir(parents=True, exist_ok=True)
        part = path.with_name(f".{path.name}.part")
        # the format's schema, not the one read back (Parquet names list items `element`, not `item`)
        with ShardWriter(part, config, frame_schema(table.column_names)) as writer:
            for row in table.filter(pc.equal(table["split"], split)).to_pylist():
                writer.append(row)
        part.replace(path)
