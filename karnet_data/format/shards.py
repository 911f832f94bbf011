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

    def __init__(self, path: Path, config: ShardConfig) -> None:
        self._path = path
        self._config = config
        self._rows: dict[str, list[Any]] = {name: [] for name in FRAME_SCHEMA.names}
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
        table = pa.Table.from_pydict(self._rows, schema=FRAME_SCHEMA)
        if self._writer is None:
            level = None if self._config.compression == "none" else self._config.compression_level
            self._writer = pq.ParquetWriter(
                self._path,
                FRAME_SCHEMA,
                compression=self._config.compression,
                compression_level=level,
            )
        self._writer.write_table(table, row_group_size=self._config.row_group_frames)
        self.rows_written += n
        self._rows = {name: [] for name in FRAME_SCHEMA.names}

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
