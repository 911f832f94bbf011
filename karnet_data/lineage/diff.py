"""What differs between two datasets: recipe, episodes, files and statistics, in words and as JSON.

The recipe (provenance.json: source description, config, library versions) is flattened to dotted keys
(`source.seed`, `config.ekf.gnss_sigma_m`; list entries that carry a `path` are keyed by it), so a
difference reads as one line: `source.seed: 4 -> 5`. Episodes are matched by id and compared by the
sha256 of their shard; files by the manifests; statistics per column of stats.json with relative change.
Two datasets are identical when their version ids are equal, and only datasets that pass verification
are compared: a version id read from a manifest says nothing about files changed since.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from karnet_data.format.dataset import Dataset, open_dataset
from karnet_data.format.integrity import IntegrityError
from karnet_data.format.metadata import FileEntry
from karnet_data.format.schema import is_derived
from karnet_data.lineage.manifest import verify

Kind = Literal["changed", "added", "removed"]
MAX_LINES = 20
STAT_WORDS = (
    "count",
    "mean",
    "std",
)  # the fields spelt out in words; min and max are in the JSON
_INFO_SKIPPED = ("schema", "class_table", "shards", "recipe_id")  # fixed tables, or compared elsewhere


@dataclass(frozen=True)
class Change:
    """One key whose value differs: `before` is None when added, `after` when removed."""

    key: str
    kind: Kind
    before: Any = None
    after: Any = None


@dataclass(frozen=True)
class StatChange:
    column: str
    field: str
    before: float | None
    after: float | None

    @property
    def relative(self) -> float | None:
        if self.before is None or self.after is None or self.before == 0:
            return None
        return (self.after - self.before) / abs(self.before)


@dataclass(frozen=True)
class EpisodeChanges:
    added: list[str]
    removed: list[str]
    changed: list[str]  # same id, different shard bytes or frame count

    def __bool__(self) -> bool:
        return bool(self.added or self.removed or self.changed)


@dataclass(frozen=True)
class DatasetDiff:
    a: str
    b: str
    version_ids: tuple[str, str]
    recipe_ids: tuple[str, str]
    recipe: list[Change]
    info: list[Change]
    episodes: EpisodeChanges
    files: list[Change]
    stats: list[StatChange]

    @property
    def identical(self) -> bool:
        return self.version_ids[0] == self.version_ids[1]

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["identical"] = self.identical
        data["stats"] = [{**asdict(s), "relative": s.relative} for s in self.stats]
        return data


# --- comparing ---------------------------------------------------------------------------------


def flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    """Nested JSON as {dotted.key: leaf}; lists of scalars stay whole, lists of objects are expanded."""
    if isinstance(data, dict):
        out: dict[str, Any] = {}
        for key, value in data.items():
            out.update(flatten(value, f"{prefix}.{key}" if prefix else str(key)))
        return out
    if isinstance(data, list) and data and all(isinstance(v, dict) for v in data):
        keyed = all("path" in v for v in data)
        out = {}
        for i, value in enumerate(data):
            tag = value["path"] if keyed else i
            out.update(
                flatten({k: v for k, v in value.items() if not keyed or k != "path"}, f"{prefix}[{tag}]")
            )
        return out
    return {prefix: data}


def compare_values(before: dict[str, Any], after: dict[str, Any]) -> list[Change]:
    """Keys added, removed or changed between two flat dicts, sorted by key."""
    changes = []
    for key in sorted(set(before) | set(after)):
        if key not in after:
            changes.append(Change(key, "removed", before=before[key]))
        elif key not in before:
            changes.append(Change(key, "added", after=after[key]))
        elif before[key] != after[key]:
            changes.append(Change(key, "changed", before[key], after[key]))
    return changes


def compare_files(before: Sequence[FileEntry], after: Sequence[FileEntry]) -> list[Change]:
    """Manifest entries by path; the values compared are {sha256, size}."""

    def by_path(files: Sequence[FileEntry]) -> dict[str, Any]:
        return {f.path: {"sha256": f.sha256, "size": f.size} for f in files}

    return compare_values(by_path(before), by_path(after))


def recipe_of(ds: Dataset) -> dict[str, Any]:
    p = ds.recipe
    recipe = {
        "source": p.source,
        "config": p.config,
        "versions": p.versions,
        "format_version": p.format_version,
    }
    return flatten(recipe)


def _episodes(ds: Dataset) -> dict[str, dict[str, Any]]:
    shas = {f.path: f.sha256 for f in ds.manifest.files}
    return {
        e.episode_id: {
            "shards": list(e.shards),
            "sha256": [shas.get(shard) for shard in e.shards],
            "frames": e.frames,
        }
        for e in ds.episode_rows()
    }


def compare_episodes(a: Dataset, b: Dataset) -> EpisodeChanges:
    ea, eb = _episodes(a), _episodes(b)
    return EpisodeChanges(
        added=sorted(set(eb) - set(ea)),
        removed=sorted(set(ea) - set(eb)),
        changed=sorted(k for k in set(ea) & set(eb) if ea[k] != eb[k]),
    )


def compare_stats(a: Dataset, b: Dataset) -> list[StatChange]:
    ca, cb = a.stats.columns, b.stats.columns
    changes = []
    for column in sorted(set(ca) | set(cb)):
        sa, sb = (c[column].to_json() if column in c else {} for c in (ca, cb))
        for field in sorted(set(sa) | set(sb)):
            if sa.get(field) != sb.get(field):
                changes.append(StatChange(column, field, sa.get(field), sb.get(field)))
    return changes


def content_problems(ds: Dataset) -> list[str]:
    """`verify`'s problems with the content files (data/, meta/): those the version id stands for."""
    return [line for line in verify(ds.store, ds.manifest) if not is_derived(line.split(": ", 1)[0])]


def open_comparable(path: Path | str) -> Dataset:
    """Open a dataset to compare it: the checks at open, then every content file hashed.

    Raises IntegrityError ("cannot compare: ...") naming the first bad file, so a comparison never
    calls a damaged dataset equal to anything.
    """
    try:
        ds = open_dataset(path)
    except IntegrityError as err:
        raise IntegrityError(f"cannot compare: {path} fails verification: {err}") from None
    problems = content_problems(ds)
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise IntegrityError(
            f"cannot compare: {path} fails verification: {ds.show(problems[0])}{more}; "
            f"run `karnet dataset verify {path}`"
        )
    return ds


def diff_datasets(path_a: Path | str, path_b: Path | str) -> DatasetDiff:
    """Compare two datasets (folders or URLs); raises DatasetError if either is not a dataset or fails verification."""
    a, b = open_comparable(path_a), open_comparable(path_b)
    info_a = flatten({k: v for k, v in a.info.to_json().items() if k not in _INFO_SKIPPED}, "info")
    info_b = flatten({k: v for k, v in b.info.to_json().items() if k not in _INFO_SKIPPED}, "info")
    return DatasetDiff(
        a=str(path_a),
        b=str(path_b),
        version_ids=(a.version_id, b.version_id),
        recipe_ids=(a.recipe_id, b.recipe_id),
        recipe=compare_values(recipe_of(a), recipe_of(b)),
        info=compare_values(info_a, info_b),
        episodes=compare_episodes(a, b),
        files=compare_files(a.manifest.files, b.manifest.files),
        stats=compare_stats(a, b),
    )


# --- in words ----------------------------------------------------------------------------------


def _value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, str):
        return value
    return json.dumps(value, sort_keys=True)


def _change_line(c: Change) -> str:
    if c.kind == "added":
        return f"  {c.key}: added ({_value(c.after)})"
    if c.kind == "removed":
        return f"  {c.key}: removed (was {_value(c.before)})"
    return f"  {c.key}: {_value(c.before)} -> {_value(c.after)}"


def _file_line(c: Change) -> str:
    tag = " (derived, not in the version id)" if is_derived(c.key) else ""
    if c.kind != "changed":
        return f"  {c.key}: only in {'B' if c.kind == 'added' else 'A'}{tag}"
    return f"  {c.key}: {c.before['sha256'][:12]} -> {c.after['sha256'][:12]}, {c.before['size']} -> {c.after['size']} bytes{tag}"


def _stat_line(column: str, changes: list[StatChange]) -> str:
    parts = []
    for s in (c for c in changes if c.field in STAT_WORDS):
        rel = f" ({s.relative:+.1%})" if s.relative is not None else ""
        parts.append(f"{s.field} {_value(s.before)} -> {_value(s.after)}{rel}")
    return f"  {column}: " + ", ".join(parts)


def _capped(lines: list[str]) -> list[str]:
    if len(lines) <= MAX_LINES:
        return lines
    return [*lines[:MAX_LINES], f"  ... and {len(lines) - MAX_LINES} more (see --json)"]


def _episode_lines(e: EpisodeChanges) -> list[str]:
    lines = [f"episodes: {len(e.added)} only in B, {len(e.removed)} only in A, {len(e.changed)} changed"]
    for word, ids in (("only in B", e.added), ("only in A", e.removed), ("changed", e.changed)):
        if ids:
            lines.append(
                f"  {word}: " + ", ".join(ids[:MAX_LINES]) + (" ..." if len(ids) > MAX_LINES else "")
            )
    return lines


def describe(d: DatasetDiff) -> list[str]:
    """The difference in words, one line each; the first lines name both datasets."""
    lines = [
        f"A {d.a}: version {d.version_ids[0][:12]}, recipe {d.recipe_ids[0][:12]}",
        f"B {d.b}: version {d.version_ids[1][:12]}, recipe {d.recipe_ids[1][:12]}",
        "identical: same version id" if d.identical else "different: the version ids differ",
    ]
    if d.recipe:
        lines.append(f"recipe: {len(d.recipe)} setting(s) differ")
        lines += _capped([_change_line(c) for c in d.recipe])
    elif d.recipe_ids[0] != d.recipe_ids[1]:
        lines.append("recipe: same settings, different recipe id (tool or format version)")
    else:
        lines.append("recipe: same")
    lines += _episode_lines(d.episodes) if d.episodes else ["episodes: same"]
    if d.files:
        lines.append(f"files: {len(d.files)} differ")
        lines += _capped([_file_line(c) for c in d.files])
    else:
        lines.append("files: same")
    if d.info:
        lines.append(f"summary (info.json): {len(d.info)} value(s) differ")
        lines += _capped([_change_line(c) for c in d.info])
    columns = sorted({s.column for s in d.stats})
    if columns:
        lines.append(f"statistics (stats.json, train split): {len(columns)} column(s) differ")
        lines += _capped([_stat_line(c, [s for s in d.stats if s.column == c]) for c in columns])
    else:
        lines.append("statistics: same")
    return lines
