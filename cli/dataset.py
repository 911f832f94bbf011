"""`karnet dataset diff | rebuild | card`: compare datasets, rerun a recipe, regenerate the card.

Plain command functions; the `dataset` group registers them (`app.command("diff")(diff)`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from .common import fails_cleanly, progress_bar

if TYPE_CHECKING:
    from karnet_data.build.rebuild import RebuildResult

DIR = typer.Argument(..., help="A dataset folder written by `karnet ingest`.")
DIR_A = typer.Argument(..., help="The first dataset folder (A).")
DIR_B = typer.Argument(..., help="The second dataset folder (B).")
REBUILD_OUT = typer.Option(None, "--out", "-o", help="Keep the rebuild in this new folder.")


@fails_cleanly
def diff(
    dir_a: Path = DIR_A,
    dir_b: Path = DIR_B,
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Say what differs: recipe settings, episodes, files, summary and statistics.

    Exit 0 when both have the same version id, 1 otherwise.
    """
    from karnet_data.lineage.diff import describe, diff_datasets

    result = diff_datasets(dir_a, dir_b)
    if as_json:
        typer.echo(json.dumps(result.to_dict(), indent=2, sort_keys=True))
    else:
        for line in describe(result):
            typer.echo(line)
    if not result.identical:
        raise typer.Exit(1)


@fails_cleanly
def rebuild(
    root: Path = DIR,
    check: bool = typer.Option(
        False, "--check", help="Rebuild into a scratch folder next to DIR, compare, and remove it."
    ),
    out: Path | None = REBUILD_OUT,
    workers: int = typer.Option(1, "--workers", "-j", min=1, help="Drives processed in parallel."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out folder."),
) -> None:
    """Rerun the recipe recorded in meta/provenance.json from its sources.

    Recorded source files are checked by sha256 first. With --check: exit 0 when the rebuilt version id
    equals the recorded one, 1 otherwise (naming the files that differ).
    """
    from karnet_data.build.rebuild import rebuild as run_rebuild
    from karnet_data.format.dataset import open_dataset

    if check == (out is not None):
        raise typer.BadParameter("pass exactly one of --check and --out NEW")
    frames = int(open_dataset(root).info.get("frames", 0)) or None
    with progress_bar("rebuild", frames) as advance:
        result = run_rebuild(
            root,
            out,
            workers=workers,
            overwrite=overwrite,
            progress=lambda kind, n: advance(n, "") if kind == "frames" else None,
        )
    _report(root, result)
    if check and not result.matches:
        raise typer.Exit(1)


def _report(root: Path, result: RebuildResult) -> None:
    for line in result.warnings:
        typer.echo(f"warning: {line}", err=True)
    if result.path is not None:
        typer.echo(f"rebuilt:    {result.path}")
    typer.echo(f"recorded:   version {result.recorded_version_id}, recipe {result.recorded_recipe_id}")
    typer.echo(f"rebuilt:    version {result.rebuilt_version_id}, recipe {result.rebuilt_recipe_id}")
    if result.matches:
        typer.echo(f"ok: the rebuild of {root} gives the recorded version id")
        return
    typer.echo(f"error: the rebuild of {root} gives another version id: {result.reason()}", err=True)
    for change in result.differing_files:
        typer.echo(f"  {change.key}: {_change_words(change.kind)}", err=True)


def _change_words(kind: str) -> str:
    return {
        "changed": "differs",
        "added": "only in the rebuild",
        "removed": "only in the recorded dataset",
    }[kind]


@fails_cleanly
def card(root: Path = DIR) -> None:
    """Regenerate the data card (README.md) from the meta files and print its path."""
    from karnet_data.build.rebuild import refresh_derived
    from karnet_data.format.schema import CARD_PATH

    manifest = refresh_derived(root)
    typer.echo(f"wrote {root / CARD_PATH} (version {manifest['version_id']})")
