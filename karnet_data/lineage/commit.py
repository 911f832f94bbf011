"""Committing a dataset's lineage: the card and manifest written last, and the checks before a refresh.

The card quotes the version id of the content files, so the content is hashed first, the card written,
and the manifest then lists the card (and any MCAP files) beside the content; the version id is unchanged
by derived files. A refresh (new card, new MCAP files) is refused when the content no longer matches the
manifest, so it never blesses damage.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from karnet_data.config import canonical_json
from karnet_data.errors import DatasetError
from karnet_data.format.dataset import Dataset, open_dataset
from karnet_data.format.schema import CARD_PATH, MANIFEST_PATH, is_derived
from karnet_data.lineage.card import render_card, sheet_files
from karnet_data.lineage.diff import Change, compare_files
from karnet_data.lineage.manifest import build_manifest, with_derived


def write_card_and_manifest(
    root: Path,
    *,
    info: dict[str, Any],
    episodes: list[dict[str, Any]],
    stats: dict[str, Any],
    provenance: dict[str, Any],
) -> dict[str, Any]:
    """Write the card (which quotes the version id of the content files), then the manifest; return it.

    `info`, `stats` and `provenance` are the meta files' JSON objects, `episodes` the rows of
    episodes.parquet, all as written to `root`.
    """
    content = build_manifest(root, exclude_derived=True)
    info, stats, provenance = (_as_written(d) for d in (info, stats, provenance))
    card = render_card(info, episodes, stats, provenance, str(content["version_id"]), sheet_files(root))
    (root / CARD_PATH).write_text(card)
    manifest = with_derived(root, content)  # the content files are hashed once
    (root / MANIFEST_PATH).write_text(canonical_json(manifest))
    return manifest


def _as_written(data: dict[str, Any]) -> dict[str, Any]:
    """`data` as its JSON file reads back (sorted keys, lists): a build's card and a refresh's are equal."""
    loaded: dict[str, Any] = json.loads(canonical_json(data))
    return loaded


def content_changes(ds: Dataset) -> list[Change]:
    """Content files (data/, meta/) that differ from the manifest; derived files are ignored."""
    recorded = [f for f in ds.manifest.entries() if not is_derived(str(f["path"]))]
    current = build_manifest(ds.root, exclude_derived=True)["files"]
    return compare_files(recorded, current)


def check_content(ds: Dataset) -> None:
    """Raise DatasetError when the content no longer matches the manifest (the fix: verify, rebuild)."""
    changes = content_changes(ds)
    if changes:
        names = ", ".join(f"{c.key} ({c.kind})" for c in changes[:5])
        raise DatasetError(
            f"{ds.root}: {len(changes)} file(s) differ from {MANIFEST_PATH}: {names}; see "
            f"`karnet dataset verify {ds.root}` or rebuild with `karnet dataset rebuild {ds.root} --out NEW`"
        )


def refresh_derived(root: Path, *, check: bool = True) -> dict[str, Any]:
    """Regenerate the card and the manifest (which then lists the MCAP files); the version id is kept."""
    ds = open_dataset(root)
    if check:
        check_content(ds)
    manifest = write_card_and_manifest(
        root,
        info=dict(ds.info.raw),
        episodes=ds.episodes().to_pylist(),
        stats=ds.stats,
        provenance=ds.provenance,
    )
    if manifest["version_id"] != ds.version_id:
        raise DatasetError(f"{root}: version id changed on refresh; run `karnet dataset verify {root}`")
    return manifest
