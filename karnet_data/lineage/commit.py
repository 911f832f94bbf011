"""Committing a dataset's lineage: the card and manifest written last, and the checks before a refresh.

The card quotes the version id of the content files, so the content is hashed first, the card written,
and the manifest then lists the card (and any MCAP files) beside the content; the version id is unchanged
by derived files. A refresh (new card, new MCAP files) is refused when the content no longer matches the
manifest, so it never blesses damage.
"""

from __future__ import annotations

from pathlib import Path

from karnet_data.errors import DatasetError
from karnet_data.files import write_text_atomically
from karnet_data.format.dataset import Dataset, open_dataset, read_content_meta
from karnet_data.format.metadata import Manifest, write_meta
from karnet_data.format.schema import CARD_PATH, MANIFEST_PATH, is_derived
from karnet_data.lineage.card import render_card, sheet_files
from karnet_data.lineage.diff import Change, compare_files
from karnet_data.lineage.manifest import build_manifest, with_derived


def write_card_and_manifest(root: Path) -> Manifest:
    """Write the card (which quotes the version id of the content files), then the manifest; return it.

    The card is rendered from the meta files as written under `root`, so a build's card and a
    refresh's are the same text.
    """
    content = build_manifest(root, exclude_derived=True)
    meta = read_content_meta(root)
    card = render_card(meta, content.version_id, sheet_files(root))
    write_text_atomically(root / CARD_PATH, card)  # a full or read-only disk: one WriteError, no half card
    manifest = with_derived(root, content)  # the content files are hashed once
    write_meta(root, manifest)
    return manifest


def content_changes(ds: Dataset) -> list[Change]:
    """Content files (data/, meta/) that differ from the manifest; derived files are ignored."""
    recorded = [f for f in ds.manifest.files if not is_derived(f.path)]
    current = build_manifest(ds.root, exclude_derived=True).files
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


def refresh_derived(root: Path, *, check: bool = True) -> Manifest:
    """Regenerate the card and the manifest (which then lists the MCAP files); the version id is kept."""
    ds = open_dataset(root)
    if check:
        check_content(ds)
    manifest = write_card_and_manifest(root)
    if manifest.version_id != ds.version_id:
        raise DatasetError(f"{root}: version id changed on refresh; run `karnet dataset verify {root}`")
    return manifest
