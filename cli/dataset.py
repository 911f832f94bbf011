"""`karnet dataset info | verify | diff | rebuild | card | upgrade`: look at, check, compare, rebuild
and convert datasets."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from .common import fails_cleanly, progress_bar
from .help_text import App
from .options import AsJson, BuildWorkers, DatasetDir, LocalDatasetDir, Overwrite, is_remote, location

if TYPE_CHECKING:
    from karnet_data.build.rebuild import RebuildResult

app = App(help="Inspect, verify and compare datasets.", no_args_is_help=True)


@app.command()
@fails_cleanly
def info(root: DatasetDir, as_json: AsJson = False) -> None:
    """Version id, episodes, frames, splits and the class histogram of a dataset."""
    from karnet_data.format.dataset import open_dataset

    data = open_dataset(root).summary()
    if as_json:
        typer.echo(json.dumps(data, indent=2, sort_keys=True))
        return
    from rich.console import Console
    from rich.table import Table

    out = Console()
    out.print(f"[bold]{data['path']}[/]  ({data['source']}, format {data['format_version']})")
    out.print(f"version id  {data['version_id']}\nrecipe id   {data['recipe_id']}")
    out.print(
        f"{data['episodes']} episodes, {data['frames']} frames at {data['fps']} Hz, split by {data['split_method']}"
    )
    table = Table("class", *data["splits"].keys(), title="class histogram")
    for c in range(9):
        table.add_row(str(c), *(str(data["class_histogram"][s][c]) for s in data["splits"]))
    table.add_row("frames", *(str(v["frames"]) for v in data["splits"].values()), style="bold")
    out.print(table)
    for line in _ekf_lines(data["ekf"]):
        out.print(line)
    dropped = ", ".join(f"{k} {v}" for k, v in sorted(data["dropped"].items()) if v)
    out.print(f"dropped: {dropped or 'none'}")


def _ekf_lines(ekf: dict[str, Any]) -> list[str]:
    """The EKF's own figures (every source), then its error against truth (simulators only)."""
    lines = []
    if ekf.get("fixes_used") is not None:
        residual = ekf.get("fix_residual_rms_m")
        lines.append(
            f"EKF: {ekf['fixes_used']} GNSS fixes used, {ekf.get('gnss_gaps', 0)} gap(s), "
            f"longest {_fmt(ekf.get('longest_gnss_gap_s'))} s"
        )
        lines.append(f"EKF: RMS distance to the fixes after update {_metres(residual)} (worst episode)")
    if ekf.get("position_rmse_m") is not None:
        lines.append(
            f"EKF vs truth: position RMSE {ekf['position_rmse_m']:.3f} m, speed RMSE {ekf['speed_rmse_mps']:.3f} m/s"
        )
    return lines


def _fmt(value: Any) -> str:
    return "n/a" if value is None or value != value else f"{float(value):.3f}"  # NaN != NaN


def _metres(value: Any) -> str:
    text = _fmt(value)
    return text if text == "n/a" else f"{text} m"


@app.command()
@fails_cleanly
def verify(root: DatasetDir) -> None:
    """Re-hash every file against the manifest; exit 1 naming each bad or missing file."""
    from karnet_data.errors import KarnetError
    from karnet_data.format.dataset import open_dataset
    from karnet_data.format.integrity import verify_lines

    ds = open_dataset(location(root), check=False)  # verify reports every problem, not the first
    try:
        rows, unread = ds.episode_rows(), []
    except KarnetError as err:  # named once here; the files' own lines say whether it was changed
        rows, unread = None, [str(err)]
    problems = verify_lines(ds.store, ds.manifest, ds.info, rows)
    for line in unread:
        typer.echo(line, err=True)
    if problems or unread:
        for line in problems:
            typer.echo(ds.show(line), err=True)
        fix = (
            f"upload it again with `karnet ingest ... --out {ds.where} --overwrite`"
            if ds.store.remote
            else f"rebuild it with `karnet dataset rebuild {ds.where} --out NEW_DIR`"
        )
        typer.echo(f"error: {ds.where}: {len(problems) + len(unread)} problem(s); {fix}", err=True)
        raise typer.Exit(1)
    typer.echo(f"ok: {len(ds.manifest.files)} files match version {ds.version_id}")


@app.command()
@fails_cleanly
def diff(
    dir_a: Annotated[
        str,
        typer.Argument(metavar="A", help="The first dataset: a folder, or a URL such as s3://bucket/prefix."),
    ],
    dir_b: Annotated[
        str,
        typer.Argument(
            metavar="B", help="The second dataset: a folder, or a URL such as s3://bucket/prefix."
        ),
    ],
    as_json: AsJson = False,
) -> None:
    """Say what differs: recipe settings, episodes, files, summary and statistics.

    Exit 0 when both have the same version id, 1 otherwise.
    """
    from karnet_data.lineage.diff import describe, diff_datasets

    result = diff_datasets(location(dir_a), location(dir_b))
    if as_json:
        typer.echo(json.dumps(result.to_dict(), indent=2, sort_keys=True))
    else:
        for line in describe(result):
            typer.echo(line)
    if not result.identical:
        raise typer.Exit(1)


@app.command()
@fails_cleanly
def rebuild(
    root: LocalDatasetDir,
    check: Annotated[
        bool,
        typer.Option("--check", help="Rebuild into a scratch folder next to DIR, compare, and remove it."),
    ] = False,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Keep the rebuild in this new folder.")
    ] = None,
    workers: BuildWorkers = 1,
    overwrite: Overwrite = False,
    sources: Annotated[
        Path | None,
        typer.Option(
            "--sources",
            help="Folder holding the source files (searched recursively).",
            show_default="the folder that holds DIR, and the folders below it",
        ),
    ] = None,
) -> None:
    """Rerun the recipe recorded in meta/provenance.json from its sources.

    Source files are found by name and sha256 under --sources, or else in the folder that holds DIR and
    the folders below it; never relative to the working directory. With --check: exit 0 when the rebuilt version id
    equals the recorded one, 1 otherwise (naming the files that differ).
    """
    from karnet_data.build.rebuild import rebuild as run_rebuild
    from karnet_data.format.dataset import open_dataset

    if check == (out is not None):
        raise typer.BadParameter("pass exactly one of --check and --out NEW")
    folder = _local(root, "rebuild")
    frames = open_dataset(folder, check=False).info.frames or None  # rebuild() checks what it needs
    with progress_bar("rebuild", frames) as advance:
        result = run_rebuild(
            folder,
            out,
            workers=workers,
            overwrite=overwrite,
            progress=lambda kind, n: advance(n, "") if kind == "frames" else None,
            sources=sources,
        )
    _report(folder, result)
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


@app.command()
@fails_cleanly
def card(root: LocalDatasetDir) -> None:
    """Regenerate the data card (README.md) from the meta files and print its path."""
    from karnet_data.format.schema import CARD_PATH
    from karnet_data.lineage.commit import refresh_derived

    folder = _local(root, "card")
    manifest = refresh_derived(folder)
    typer.echo(f"wrote {folder / CARD_PATH} (version {manifest.version_id})")


@app.command()
@fails_cleanly
def show(
    root: LocalDatasetDir,
    episode: Annotated[
        str | None,
        typer.Option(
            "--episode", "-e", metavar="ID", help="The episode to draw.", show_default="the first episode"
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            "-o",
            help="The PNG to write. Left out: DIR/sheets/EPISODE.png, listed in the dataset's manifest "
            "and linked from its card (its version id does not change).",
        ),
    ] = None,
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite", help="Replace a contact sheet karnet drew at --out (never another file)."
        ),
    ] = False,
    frames: Annotated[int, typer.Option("--frames", min=1, max=40, help="Frames on the sheet.")] = 12,
) -> None:
    """Draw a contact sheet of an episode: frames labelled with time, action class, steering and
    acceleration; the EKF track against the GNSS fixes; the class timeline and the control traces."""
    from karnet_data.export.sheet import first_episode, sheet_path, write_sheet
    from karnet_data.format.dataset import open_dataset
    from karnet_data.lineage.commit import check_content, refresh_derived

    ds = open_dataset(_local(root, "show"))
    episode_id = episode if episode is not None else first_episode(ds)
    if out is not None:
        if out.resolve().is_relative_to(ds.root.resolve()):
            raise typer.BadParameter(
                f"--out {out} lies inside the dataset {ds.root}; leave --out out to write into "
                f"{ds.root}/sheets/ (listed in its manifest), or choose a file outside it"
            )
        typer.echo(f"wrote {write_sheet(ds, episode_id, out, overwrite=overwrite, frames=frames)}")
        return
    check_content(ds)  # refuse before writing into a damaged dataset
    # the dataset's own derived view, regenerated from the content: replaced freely, like mcap/
    path = write_sheet(ds, episode_id, sheet_path(ds, episode_id), overwrite=True, frames=frames)
    refresh_derived(ds.root, check=False)
    typer.echo(f"wrote {path}")


@app.command()
@fails_cleanly
def upgrade(
    root: LocalDatasetDir,
    out: Annotated[Path, typer.Option("--out", "-o", help="The new folder for the converted dataset.")],
    overwrite: Overwrite = False,
) -> None:
    """Convert a dataset of format 1 or 2.0 to the current format (2.1: `command` a ClassLabel, columns with
    shape, names and units in info.json; from 1 also images as struct<bytes, path> and split folders).

    DIR is only read; the new dataset gets its own manifest and version id, and verifies.
    """
    from karnet_data.build.upgrade import upgrade_dataset

    result = upgrade_dataset(_local(root, "upgrade"), out, overwrite=overwrite)
    typer.echo(
        f"upgraded {result.frames} frames to {out}: version id {result.version_id} "
        f"(was {result.old_version_id})"
    )


def _local(root: str, command: str) -> Path:
    """`root` as a folder; a URL is refused in one line (these commands write into or beside it)."""
    if is_remote(root):
        from karnet_data.errors import DatasetError

        raise DatasetError(
            f"{root}: `karnet dataset {command}` needs a local dataset folder (object storage is read by "
            "info, verify, diff, train and eval-classifier); copy the dataset to a local folder first"
        )
    return Path(root)
