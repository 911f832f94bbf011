"""Writing frame shards: one sequential pyarrow writer per shard, fixed compression, fixed row groups.

A shard holds one episode (so episodes never span shards and workers write shards independently);
row groups hold at most `row_group_frames` frames. No pandas round trip: bytes depend only on the rows,
the schema and the pyarrow version.

Columns are built from their buffers (`column`) rather than with `pa.array` / `Table.from_pydict`: the
same arrays, but pyarrow's Python-object conversion imports pandas on first use (about 0.8 s of CPU per
worker process) to check for pandas objects, which a shard never holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import numpy as np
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
    """Writes a shard one row group at a time, each from whole columns (`column`, `from_numpy`)."""

    def __init__(self, path: Path, config: ShardConfig, schema: pa.Schema = FRAME_SCHEMA) -> None:
        """`schema`: FRAME_SCHEMA, or part of it for an upgraded dataset built before some columns."""
        self._path = path
        self._config = config
        self._schema = schema
        self._writer: pq.ParquetWriter | None = None
        self.rows_written = 0

    def write_group(self, columns: dict[str, pa.Array]) -> None:
        """The next row group (at most `row_group_frames` rows; every group but the last exactly that
        many, so the bytes depend on the rows alone)."""
        table = pa.Table.from_arrays([columns[f.name] for f in self._schema], schema=self._schema)
        self._write(table)

    def _write(self, table: pa.Table) -> None:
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
        self.rows_written += table.num_rows

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


_NUMPY_TYPES = {
    pa.int8(): np.int8,
    pa.int32(): np.int32,
    pa.int64(): np.int64,
    pa.float32(): np.float32,
    pa.float64(): np.float64,
}
_MAX_OFFSET = 2**31 - 1  # int32 offsets of string and binary arrays


def column(kind: pa.DataType, values: list[Any]) -> pa.Array:
    """`pa.array(values, type=kind)` for the types of the frame and episode schemas (None: null), from
    buffers.

    Anything else (another type, a None inside a list, an oversized binary column) goes through
    `pa.array` itself.
    """
    built = _from_buffers(kind, values)
    return pa.array(values, type=kind) if built is None else built


def _from_buffers(kind: pa.DataType, values: list[Any]) -> pa.Array | None:
    n = len(values)
    valid = [v is not None for v in values]
    nulls = n - sum(valid)
    bitmap = None if nulls == 0 else pa.py_buffer(np.packbits(np.array(valid), bitorder="little"))
    dtype = _NUMPY_TYPES.get(kind)
    if dtype is not None:
        data = np.array([0 if v is None else v for v in values], dtype=dtype)
        return pa.Array.from_buffers(kind, n, [bitmap, pa.py_buffer(data)], null_count=nulls)
    if kind in (pa.string(), pa.binary()):
        blobs = [b"" if v is None else v.encode() if isinstance(v, str) else bytes(v) for v in values]
        offsets = np.zeros(n + 1, np.int64)
        np.cumsum([len(b) for b in blobs], out=offsets[1:])
        if offsets[-1] > _MAX_OFFSET:
            return None
        buffers = [bitmap, pa.py_buffer(offsets.astype(np.int32)), pa.py_buffer(b"".join(blobs))]
        return pa.Array.from_buffers(kind, n, buffers, null_count=nulls)
    if pa.types.is_fixed_size_list(kind) and kind.value_type == pa.float64():
        size = kind.list_size
        rows = [[0.0] * size if v is None else list(v) for v in values]
        if any(len(r) != size or None in r for r in rows):
            return None
        child = pa.Array.from_buffers(
            pa.float64(), n * size, [None, pa.py_buffer(np.array(rows, np.float64))]
        )
        return pa.Array.from_buffers(kind, n, [bitmap], null_count=nulls, children=[child])
    if pa.types.is_list(kind):  # variable-size lists (episodes.parquet: shards, source files)
        if not all(v is None or isinstance(v, list | tuple) for v in values):
            return None
        lengths = [0 if v is None else len(v) for v in values]
        offsets = np.zeros(n + 1, np.int64)
        np.cumsum(lengths, out=offsets[1:])
        if offsets[-1] > _MAX_OFFSET:
            return None
        child = column(kind.value_type, [x for v in values if v is not None for x in v])
        buffers = [bitmap, pa.py_buffer(offsets.astype(np.int32))]
        return pa.Array.from_buffers(kind, n, buffers, null_count=nulls, children=[child])
    if pa.types.is_struct(kind):
        if not all(v is None or isinstance(v, dict) for v in values):
            return None
        children = [column(f.type, [None if v is None else v.get(f.name) for v in values]) for f in kind]
        return pa.Array.from_buffers(kind, n, [bitmap], null_count=nulls, children=children)
    return None


def from_numpy(kind: pa.DataType, values: np.ndarray, valid: np.ndarray | None = None) -> pa.Array:
    """A column of a numeric or fixed-size-list `kind` from an (n,) or (n, size) array; null where
    `valid` is False (None: no nulls). NaN stays NaN."""
    n = len(values)
    nulls = 0 if valid is None else n - int(np.count_nonzero(valid))
    bitmap = None if valid is None or nulls == 0 else pa.py_buffer(np.packbits(valid, bitorder="little"))
    if pa.types.is_fixed_size_list(kind):
        flat = np.ascontiguousarray(values, _NUMPY_TYPES[kind.value_type]).reshape(n * kind.list_size)
        child = pa.Array.from_buffers(kind.value_type, len(flat), [None, pa.py_buffer(flat)])
        return pa.Array.from_buffers(kind, n, [bitmap], null_count=nulls, children=[child])
    data = np.ascontiguousarray(values, _NUMPY_TYPES[kind])
    return pa.Array.from_buffers(kind, n, [bitmap, pa.py_buffer(data)], null_count=nulls)
