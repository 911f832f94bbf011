"""One way to do each thing, checked on the source of karnet_data: meta files are written by their
records alone (format/metadata.py), shards by the one shard writer path (stages/frame_rows.py), and no
module probes a drive or a source with `hasattr` (typed seams instead: `stages.frame_pool.CameraJobs`)."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "karnet_data"
RECORDS = "format/metadata.py"
META_NAMES = {"INFO_PATH", "STATS_PATH", "PROVENANCE_PATH", "MANIFEST_PATH", "EPISODES_PATH"}
WRITES = {"write_text", "write_bytes", "write_table", "ParquetWriter", "open", "dump"}
# episodes.parquet; the ShardWriter's shards; a DAgger drive log (a source file, like a bag: no dataset's)
PARQUET_WRITERS = (RECORDS, "format/shards.py", "sources/highway/drive_log.py")


def modules() -> Iterator[tuple[str, ast.Module]]:
    for path in sorted(PACKAGE.rglob("*.py")):
        yield path.relative_to(PACKAGE).as_posix(), ast.parse(path.read_text("utf-8"))


def calls(tree: ast.AST) -> Iterator[tuple[str, ast.Call]]:
    """Every call with the name it is made by (`write_text` for `(root / INFO_PATH).write_text(...)`)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            func = node.func
            if isinstance(func, ast.Attribute):
                yield func.attr, node
            elif isinstance(func, ast.Name):
                yield func.id, node


def names_in(node: ast.AST) -> set[str]:
    return {n.id for n in ast.walk(node) if isinstance(n, ast.Name)} | {
        n.attr for n in ast.walk(node) if isinstance(n, ast.Attribute)
    }


def forbidden(rule: str, module: str, name: str, call: ast.Call) -> bool:
    if rule == "meta":  # a write that names a meta file or its canonical JSON
        mentions = names_in(call) & (META_NAMES | {"canonical_json"})
        return module != RECORDS and name in WRITES and bool(mentions)
    if rule == "parquet":
        writes = name in {"write_table", "ParquetWriter"} and "pq" in names_in(call.func)
        return writes and module not in PARQUET_WRITERS
    if rule == "shard":
        return name == "ShardWriter" and module != "stages/frame_rows.py"
    return name == "hasattr"


def offenders(rule: str) -> list[str]:
    return [
        f"{module}:{call.lineno} {ast.unparse(call)[:80]}"
        for module, tree in modules()
        for name, call in calls(tree)
        if forbidden(rule, module, name, call)
    ]


def test_no_module_but_the_records_writes_a_meta_file() -> None:
    assert offenders("meta") == []


def test_parquet_files_are_written_by_the_shard_writer_and_the_episode_records_only() -> None:
    assert offenders("parquet") == []


def test_shards_are_written_by_the_one_shard_writer_path() -> None:
    assert offenders("shard") == []


def test_no_module_probes_a_drive_or_a_source_with_hasattr() -> None:
    assert offenders("hasattr") == []


@pytest.mark.parametrize(
    ("source", "rule"),
    [
        ("(root / INFO_PATH).write_text(canonical_json(info))", "meta"),
        ("path.write_text(canonical_json(data))", "meta"),
        ("pq.write_table(table, root / EPISODES_PATH)", "meta"),
        ("pq.write_table(table, path)", "parquet"),
        ("ShardWriter(path, config)", "shard"),
        ("hasattr(drive, 'iter_camera_jobs')", "hasattr"),
    ],
)
def test_the_checks_see_what_they_forbid(source: str, rule: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(f"{__name__}.modules", lambda: iter([("build/pipeline.py", ast.parse(source))]))
    assert len(offenders(rule)) == 1
