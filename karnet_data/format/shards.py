"""Writing frame shards: one sequential pyarrow writer per shard, fixed compression, fixed row groups.

A shard holds one episode (so episodes never span shards and workers write shards independently);
row groups hold at most `row_group_frames` frames. No pandas round trip: bytes depend only on the rows,
the schema and the pyarrow version.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import pyarrow as pa
import pyarrow.parquet as pq

from karnet_data.errors import ConfigError
from karnet_data.format.schema import FRAME_SCHEMA


@dataclass(frozen=True, kw_only=True)
class ShardConfig:
    row_group_frames: int = 256
    compression: Literal["zstd", "snappy", "none"] = "zstd"
    compression_level: int = 3

    def __post_init__(self) -> None:
        if not 1 <= self.row_group_frames <= 256:
            raise ConfigError(f"row_group_frames must be in 1..256, got {self.row_group_frames}")


class ShardWriter:
    """Buffers rows and writes a row group every `row_group_frames` rows."""

    def __init__(self, path: Path, config: ShardConfig, schema: pa.Schema = FRAME_SCHEMA) -> None:
        """`schema`: FRAME_SCHEMA, or part of it for an upgraded dataset built before some columns."""
        self._path = path
        self._config = config
        self._schema = schema
        self._rows: dict[str, list[Any]] = {name: [] for name in schema.names}
        self._writer: pq.ParquetWriter | None = None
        self.rows_written = 0

    def append(self, row: dict[str, Any]) -> None:
        for name, values in self._rows.items():
            values.append(row[name])
        if len(self._rows["t_ns"]) >= self._config.row_group_frames:
            self._flush()

    def _flush(self) -> None:
        n = len(self._rows["t_ns"])
        if n == 0:
            return
        table = pa.Table.from_pydict(self._rows, schema=self._schema)
        if self._writer is None:
            self._path.parent.mkdir(parents=True, exist_ok=True)  # data/{split}/
            level = None if self._config.compression == "none" else self._config.compression_level
            self._writer = pq.ParquetWriter(
                self._path,
                self._schema,
                compression=self._config.compression,
                compression_level=level,
            )
        self._writer.write_table(table, row_group_size=self._config.row_group_frames)
        self.rows_written += n
        self._rows = {name: [] for name in self._schema.names}

    def close(self) -> None:
        self._flush()
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
