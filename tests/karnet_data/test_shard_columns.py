"""`format.shards.column` builds the arrays `pa.array` would, so shards keep their bytes, without pandas."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from karnet_data.format.schema import FRAME_SCHEMA
from karnet_data.format.shards import ShardConfig, ShardWriter, column


def _value(kind: pa.DataType, rng: np.random.Generator, k: int) -> Any:
    if k % 5 == 3:
        return None
    if pa.types.is_struct(kind):
        return {"bytes": rng.bytes(int(rng.integers(0, 40))), "path": None if k % 2 else f"p{k}"}
    if pa.types.is_fixed_size_list(kind):
        return [float(v) for v in rng.normal(size=kind.list_size)]
    if pa.types.is_floating(kind):
        return math.nan if k % 7 == 1 else float(rng.normal())
    if pa.types.is_integer(kind):
        return int(rng.integers(-100, 100))
    return f"é{k}" * int(rng.integers(0, 4))


def _rows(n: int, seed: int = 0) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    return [{f.name: _value(f.type, rng, k + i) for i, f in enumerate(FRAME_SCHEMA)} for k in range(n)]


def test_every_column_equals_pa_array() -> None:
    rows = _rows(23)
    for f in FRAME_SCHEMA:
        values = [r[f.name] for r in rows]
        ours = column(f.type, values)
        assert ours.type == f.type
        ours.validate(full=True)
        theirs = pa.array(values, type=f.type)
        assert ours.null_count == theirs.null_count
        assert repr(ours.to_pylist()) == repr(theirs.to_pylist()), f.name  # repr: nan equals nan


def write_rows(path: Path, rows: list[dict[str, Any]], config: ShardConfig) -> None:
    """`rows` through ShardWriter in row groups of `config.row_group_frames`, columns from `column`."""
    size = config.row_group_frames
    with ShardWriter(path, config) as writer:
        for start in range(0, len(rows), size):
            part = rows[start : start + size]
            writer.write_group({f.name: column(f.type, [r[f.name] for r in part]) for f in FRAME_SCHEMA})


def test_shard_bytes_equal_a_from_pydict_write(tmp_path: Path) -> None:
    rows, config = _rows(300, seed=1), ShardConfig()
    write_rows(tmp_path / "ours.parquet", rows, config)
    with pq.ParquetWriter(
        tmp_path / "theirs.parquet", FRAME_SCHEMA, compression="zstd", compression_level=3
    ) as w:
        for start in (0, 256):
            part = rows[start : start + 256]
            table = pa.Table.from_pydict({n: [r[n] for r in part] for n in FRAME_SCHEMA.names}, FRAME_SCHEMA)
            w.write_table(table, row_group_size=256)
    assert (tmp_path / "ours.parquet").read_bytes() == (tmp_path / "theirs.parquet").read_bytes()


def test_the_episode_schema_columns_equal_pa_array() -> None:
    rows: list[dict[str, Any]] = [
        {
            "episode_id": "a",
            "shards": ["data/train/s.parquet", "data/test/s.parquet"],
            "frames": 3,
            "ekf": 0.5,
        },
        {"episode_id": "b", "shards": [], "frames": None, "ekf": None},
        {"episode_id": None, "shards": None, "frames": 7, "ekf": math.nan},
    ]
    for name, kind in (
        ("episode_id", pa.string()),
        ("shards", pa.list_(pa.string())),
        ("frames", pa.int64()),
    ):
        values = [r[name] for r in rows]
        ours, theirs = column(kind, values), pa.array(values, type=kind)
        ours.validate(full=True)
        assert ours.equals(theirs), name


def test_other_values_fall_back_to_pa_array() -> None:
    kind = pa.list_(pa.float64(), 2)
    assert column(kind, [[1.0, None], None]).to_pylist() == [[1.0, None], None]
    assert column(pa.list_(pa.int64()), [[1, 2], [], (3,)]).to_pylist() == [[1, 2], [], [3]]
    assert column(pa.list_(pa.string()), [["a"], "b"]).to_pylist() == [["a"], ["b"]]  # pa.array's reading
    assert column(pa.large_string(), ["x", None]).to_pylist() == ["x", None]


def test_writing_a_shard_does_not_import_pandas(tmp_path: Path) -> None:
    code = (
        "import sys; from pathlib import Path; "
        "from karnet_data.format.shards import ShardConfig; "
        "from tests.karnet_data.test_shard_columns import _rows, write_rows; "
        f"write_rows(Path({str(tmp_path / 's.parquet')!r}), _rows(5), ShardConfig()); "
        "print('pandas' in sys.modules)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False"
