"""Checking a dataset against its manifest while reading it: cheaply at open, each shard as it is read.

At open (`check_manifest`): every file the manifest lists is present, inside the dataset (no symlink or
`..` leading out of it) and of its recorded size; the meta files, small, are hashed in full (a truncated
or edited `meta/episodes.parquet` is caught here). A shard is hashed the first time it is read in full
(`read_shard`): the bytes are read once, hashed, and parsed from memory, so verifying costs one sha256
pass over bytes the reader needs anyway. Every problem is one IntegrityError naming the file and
`karnet dataset verify`, which re-hashes everything.

Ids and contents are bound together at open as well (`agreement_lines`, the one function that both
every reader and `karnet dataset verify` run): the manifest's version id is the hash of what it lists
(a hand-edited id is refused), info.json's shards are those of meta/episodes.parquet and listed in the
manifest, and each shard holds exactly its episode's frames of its split (episode ids and split from
the Parquet footer's column statistics, the frame count from its row count: one small read per
shard). `verify_lines` is `verify`'s whole check: those, plus every file re-hashed.

Every function takes the dataset as a folder (Path) or a `Store` (format/store.py): on object storage
the sizes at open come from one listing of the prefix, and a listed path may not be absolute or climb
with `..` (keys have no symlinks).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from karnet_data.config import canonical_json
from karnet_data.errors import DatasetError
from karnet_data.format.metadata import DatasetInfo, EpisodeRow, FileEntry, Manifest
from karnet_data.format.schema import (
    DATA_DIR,
    EPISODES_PATH,
    INFO_PATH,
    MANIFEST_PATH,
    META_DIR,
    SPLITS,
    is_derived,
)
from karnet_data.format.store import Store, open_store

REMOTE_FOOTERS = 8  # footers read at once from object storage (one request each)


class IntegrityError(DatasetError):
    """A dataset's files do not match its manifest (the fix: `karnet dataset verify`, then a rebuild)."""


def _fix(root: Path | Store) -> str:
    return f"run `karnet dataset verify {root.where if isinstance(root, Store) else root}`"


def leaves(root: Path, relpath: str) -> bool:
    """True when `root / relpath` (through `..` or a symlink on the way) lies outside the dataset."""
    return Path(relpath).is_absolute() or not (root / relpath).resolve().is_relative_to(root.resolve())


def _climbs(relpath: str) -> bool:
    """An object key that is absolute or climbs with `..` (a remote dataset's only way out)."""
    return relpath.startswith("/") or ".." in relpath.split("/")


def outside_lines(root: Path | Store, manifest: Manifest) -> list[str]:
    """`verify`'s lines for listed files that lead outside the dataset (a hash alone cannot tell)."""
    store = open_store(root)
    if store.local is None:
        return [f"{e.path}: leads outside the dataset" for e in manifest.files if _climbs(e.path)]
    folder = store.local
    return [
        f"{e.path}: leads outside the dataset (to {(folder / e.path).resolve()})"
        for e in manifest.files
        if leaves(folder, e.path)
    ]


def inside(root: Path, relpath: str) -> Path:
    """`root / relpath`, refused when it leads outside the dataset."""
    path = root / relpath
    if leaves(root, relpath):
        raise IntegrityError(
            f"{path}: leads outside the dataset (to {path.resolve()}); karnet reads only files inside "
            f"{root}; {_fix(root)}"
        )
    return path


def inside_store(store: Store, relpath: str) -> str:
    """`relpath`, refused when it leads outside the dataset (`inside` for a folder)."""
    if store.local is not None:
        inside(store.local, relpath)
    elif _climbs(relpath):
        raise IntegrityError(
            f"{store.show(relpath)}: leads outside the dataset; karnet reads only files inside "
            f"{store.where}; {_fix(store)}"
        )
    return relpath


def check_entry(store: Store, entry: FileEntry, sizes: dict[str, int] | None = None) -> str:
    """Presence, place and size of one listed file (`sizes`: a remote listing); return its name."""
    inside_store(store, entry.path)
    path = store.show(entry.path)
    size = sizes.get(entry.path) if sizes is not None else store.size(entry.path)
    if size is None:
        raise IntegrityError(f"{path}: listed in {MANIFEST_PATH} but missing; {_fix(store)}")
    if size != entry.size:
        raise IntegrityError(
            f"{path}: {size} bytes, {MANIFEST_PATH} records {entry.size} (the file was changed or "
            f"truncated); {_fix(store)}"
        )
    return path


def check_digest(root: Path | Store, path: Path | str, actual: str, entry: FileEntry) -> None:
    if actual != entry.sha256:
        raise IntegrityError(
            f"{path}: sha256 {actual[:12]} differs from {MANIFEST_PATH} ({entry.sha256[:12]}): the file "
            f"was modified; {_fix(root)}"
        )


def check_manifest(
    root: Path | Store, manifest: Manifest, shards: Iterable[str], meta: Iterable[str]
) -> None:
    """The cheap check at open; `shards` (from info.json) must be listed, `meta` read files inside.

    Derived files are only checked to lie inside: `karnet dataset card` must be able to replace a
    missing or edited card, and no command reads them as data.
    """
    store = open_store(root)
    for relpath in meta:
        inside_store(store, relpath)
    listed = {e.path for e in manifest.files}
    for shard in shards:
        if shard not in listed:
            raise IntegrityError(f"{store.show(shard)}: a shard not listed in {MANIFEST_PATH}; {_fix(store)}")
    sizes = store.sizes() if store.remote else None  # one listing instead of a request per file
    for entry in manifest.files:
        if is_derived(entry.path):
            inside_store(store, entry.path)
            continue
        path = check_entry(store, entry, sizes)
        if entry.path.startswith(f"{META_DIR}/"):  # a few kB each: hashing them is free
            check_digest(store, path, store.sha256(entry.path), entry)


@dataclass(frozen=True)
class Shard:
    path: Path | str  # the local file, or a remote one's URL
    table: pa.Table  # every column, or those asked for that the file has
    group_rows: tuple[int, ...]  # rows of each row group, in order (where a frame's image lives)
    names: tuple[str, ...]  # every column of the file, to name those asked for and missing


def read_shard(
    root: Path | Store,
    manifest: Manifest,
    relpath: str,
    verified: set[str],
    columns: Sequence[str] | None = None,
) -> Shard:
    """A shard (all of it, or those of `columns` it has), its bytes checked against the manifest.

    The whole file is read once: hashed the first time (then added to `verified`), and parsed from
    memory, so a projection costs no second read and decodes only its columns. A shard that pyarrow
    cannot parse is an IntegrityError.
    """
    store = open_store(root)
    entry = next((e for e in manifest.files if e.path == relpath), None)
    if entry is None:
        raise IntegrityError(f"{store.show(relpath)}: a shard not listed in {MANIFEST_PATH}; {_fix(store)}")
    check_entry(store, entry)
    path: Path | str = store.local / relpath if store.local is not None else store.show(relpath)
    data = store.read_bytes(relpath)
    if relpath not in verified:
        check_digest(store, path, hashlib.sha256(data).hexdigest(), entry)
        verified.add(relpath)
    try:
        parquet = pq.ParquetFile(pa.BufferReader(data))
        names = tuple(parquet.schema_arrow.names)
        table = parquet.read(columns=None if columns is None else [c for c in columns if c in names])
        meta = parquet.metadata
        groups = tuple(meta.row_group(g).num_rows for g in range(meta.num_row_groups))
        return Shard(path, table, groups, names)
    except (pa.ArrowException, OSError) as err:
        raise IntegrityError(f"{path}: not a readable shard ({err}); {_fix(store)}") from None


# --- ids and contents bound together ------------------------------------------------------------------


def version_id_of(files: Sequence[FileEntry]) -> str:
    """The version id: sha256 of the canonical list of the content files (derived files left out)."""
    content = [f.to_json() for f in sorted(files, key=lambda f: f.path) if not is_derived(f.path)]
    return hashlib.sha256(canonical_json(content).encode()).hexdigest()


def problem(root: Path | Store, line: str) -> IntegrityError:
    """An `agreement_lines` line as the one-line error a reader raises (its file named in full)."""
    store = open_store(root)
    relpath, _, text = line.partition(": ")
    return IntegrityError(f"{store.show(relpath)}: {text}; {_fix(store)}")


def agreement_lines(
    root: Path | Store, manifest: Manifest, info: DatasetInfo, rows: Sequence[EpisodeRow]
) -> list[str]:
    """What binds the ids to the contents, as `verify` lines ("RELPATH: problem"): the version id, the
    shards of info.json against the manifest and the episode table, and each shard's footer against
    its row of the table (see the module docstring). Empty when all agree."""
    store = open_store(root)
    lines = []
    actual = version_id_of(manifest.files)
    if actual != manifest.version_id:
        lines.append(
            f"{MANIFEST_PATH}: version_id {manifest.version_id[:12]} is not the hash of the files it lists "
            f"({actual[:12]}): the manifest was edited"
        )
    listed = {e.path for e in manifest.files}
    lines += [f"{s}: a shard not listed in {MANIFEST_PATH}" for s in info.shards if s not in listed]
    lines += _table_lines(info, rows)
    shards = [(row, rel) for row in rows for rel in row.shards if rel in listed and not _outside(store, rel)]
    return lines + [line for line in _footer_lines(store, shards) if line]


def _table_lines(info: DatasetInfo, rows: Sequence[EpisodeRow]) -> list[str]:
    lines = []
    table_shards = sorted(s for row in rows for s in row.shards)
    if table_shards != sorted(info.shards):
        odd = sorted(set(table_shards) ^ set(info.shards)) or table_shards
        lines.append(f"{INFO_PATH}: its shards are not those of {EPISODES_PATH} (e.g. {odd[0]})")
    frames = sum(row.frames for row in rows)
    if (info.episodes, info.frames) != (len(rows), frames):
        lines.append(
            f"{INFO_PATH}: {info.episodes} episodes of {info.frames} frames, {EPISODES_PATH} holds "
            f"{len(rows)} of {frames}"
        )
    return lines


def _outside(store: Store, relpath: str) -> bool:
    return leaves(store.local, relpath) if store.local is not None else _climbs(relpath)


def _footer_lines(store: Store, shards: list[tuple[EpisodeRow, str]]) -> list[str | None]:
    if store.local is not None or len(shards) < 2:
        return [_shard_line(store, row, rel) for row, rel in shards]
    with ThreadPoolExecutor(REMOTE_FOOTERS, thread_name_prefix="footer") as pool:  # a request each
        return list(pool.map(lambda job: _shard_line(store, *job), shards))


def _shard_line(store: Store, row: EpisodeRow, relpath: str) -> str | None:
    """The problem of one shard against its episode's row, from its footer (None: it agrees): it holds
    that episode alone, its folder's split among its splits, and exactly the episode's frames of the
    splits it holds (one split per shard as karnet writes them; a shard of several splits adds up)."""
    try:
        meta, (episodes, splits) = _footer(store, relpath)
    except (OSError, pa.ArrowException, DatasetError) as err:
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        return f"{relpath}: not a readable shard ({first})"
    if episodes != {row.episode_id}:
        held = ", ".join(sorted(episodes)) or "no frames"
        return (
            f"{relpath}: holds episode {held}, {EPISODES_PATH} lists it for episode {row.episode_id}: "
            "a shard of another dataset or episode"
        )
    expected = sum(row.split_frames.get(s, 0) for s in splits)
    folder = _split_of(relpath)
    if meta.num_rows != expected or (folder is not None and folder not in splits):
        return (
            f"{relpath}: {meta.num_rows} frames of split {', '.join(sorted(splits))}, {EPISODES_PATH} records "
            f"{expected} there for episode {row.episode_id}"
        )
    return None


def _footer(store: Store, relpath: str) -> tuple[pq.FileMetaData, tuple[set[str], ...]]:
    """A shard's footer and its episode ids and splits (from the statistics, else from those columns)."""
    source = store.open_input(relpath)
    try:
        meta = pq.read_metadata(source)
        return meta, _footer_values(meta, ("episode_id", "split")) or _column_values(source)
    finally:
        if not isinstance(source, str):
            source.close()


def _split_of(relpath: str) -> str | None:
    """The split a shard's folder names (`data/train/shard-00000.parquet`), None for another layout."""
    parts = relpath.split("/")
    return parts[1] if len(parts) == 3 and parts[0] == DATA_DIR and parts[1] in SPLITS else None


def _footer_values(meta: pq.FileMetaData, names: tuple[str, ...]) -> tuple[set[str], ...] | None:
    """Each column's values as the row groups' min/max statistics give them (a column holding one value
    has min == max); None where a group has no statistics (read the columns instead)."""
    leaves = {meta.schema.column(i).path: i for i in range(meta.num_columns)}
    if any(name not in leaves for name in names):
        return None
    found: list[set[str]] = [set() for _ in names]
    for g in range(meta.num_row_groups):
        group = meta.row_group(g)
        for values, name in zip(found, names, strict=True):
            stats = group.column(leaves[name]).statistics
            if group.num_rows and (stats is None or not stats.has_min_max):
                return None
            if group.num_rows:
                values.update((str(stats.min), str(stats.max)))
    return tuple(found)


def _column_values(source: str | pa.NativeFile) -> tuple[set[str], ...]:
    if not isinstance(source, str):
        source.seek(0)
    table = pq.read_table(source, columns=["episode_id", "split"])
    return tuple(set(map(str, table[name].unique().to_pylist())) for name in ("episode_id", "split"))


def file_lines(root: Path | Store, manifest: Manifest) -> list[str]:
    """Every listed file present with its size and sha256, and every file listed, as `verify` lines;
    a file that leads outside the dataset is left to `outside_lines` (named once, never read)."""
    store = open_store(root)
    problems: list[str] = []
    recorded = {f.path: f for f in manifest.files}
    sizes = {rel: size for rel, size in store.sizes().items() if rel != MANIFEST_PATH}
    for relpath, entry in sorted(recorded.items()):
        if _outside(store, relpath):
            continue
        if relpath not in sizes:
            problems.append(f"{relpath}: missing")
        elif sizes[relpath] != entry.size:
            problems.append(f"{relpath}: size {sizes[relpath]} != recorded {entry.size}")
        elif store.sha256(relpath) != entry.sha256:
            problems.append(f"{relpath}: sha256 differs from the manifest (the file was modified)")
    unlisted = sorted(set(sizes) - set(recorded))
    return problems + [
        f"{relpath}: not in the manifest" for relpath in unlisted if not _outside(store, relpath)
    ]


def verify_lines(
    root: Path | Store, manifest: Manifest, info: DatasetInfo, rows: Sequence[EpisodeRow] | None
) -> list[str]:
    """`karnet dataset verify`: every problem, one line each naming the file; at least what any reader
    checks at open (`check_manifest`'s files are among `file_lines`', `agreement_lines` whole).
    `rows` None: meta/episodes.parquet could not be read (reported by the caller)."""
    lines = outside_lines(root, manifest) + file_lines(root, manifest)
    if rows is not None:
        lines += [line for line in agreement_lines(root, manifest, info, rows) if line not in lines]
    return lines
