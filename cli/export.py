"""`karnet export mcap`: write episodes as MCAP files for Foxglove."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from .common import fails_cleanly, progress_bar
from .help_text import App
from .options import LocalDatasetDir, is_remote

if TYPE_CHECKING:
    from karnet_data.format.dataset import Dataset

app = App(help="Export a dataset for viewing in other tools.", no_args_is_help=True)


@app.callback()
def _group() -> None:
    """Export a dataset for viewing in other tools."""  # a callback keeps `mcap` a subcommand


@app.command()
@fails_cleanly
def mcap(
    root: LocalDatasetDir,
    episode: Annotated[
        str | None, typer.Option("--episode", "-e", metavar="ID", help="Export this episode only.")
    ] = None,
    all_episodes: Annotated[bool, typer.Option("--all", help="Export every episode.")] = False,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            "-o",
            help="With --episode: the .mcap file; with --all: a folder. Left out: DIR/mcap/, "
            "listed in the dataset's manifest (its version id does not change).",
        ),
    ] = None,
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite",
            help="Replace MCAP files karnet wrote that already exist at --out (never another file).",
        ),
    ] = False,
) -> None:
    """Camera frames (foxglove.CompressedImage), EKF states, IMU, GNSS, vehicle signals and action classes.

    Open the file in Foxglove: the Image panel shows /camera/front, the Plot panel /ekf/corrected.east_m,
    /vehicle.speed_mps or /action.class, the Map panel /gnss. The same dataset gives the same bytes.
    """
    from karnet_data.format.dataset import open_dataset

    if (episode is None) == (not all_episodes):
        raise typer.BadParameter("pass exactly one of --episode ID and --all")
    if is_remote(root):
        from karnet_data.errors import DatasetError

        raise DatasetError(
            f"{root}: `karnet export mcap` needs a local dataset folder (object storage is read by info, "
            "verify, diff, train and eval-classifier); copy the dataset to a local folder first"
        )
    ds = open_dataset(root)
    if out is not None:
        _refuse_inside(ds, out)
    paths = _all(ds, out, overwrite) if episode is None else [_one(ds, episode, out, overwrite)]
    for path in paths:
        typer.echo(f"wrote {path}")


def _refuse_inside(ds: Dataset, out: Path) -> None:
    """An --out inside the dataset would add files its manifest does not list."""
    if out.resolve().is_relative_to(ds.root.resolve()):
        raise typer.BadParameter(
            f"--out {out} lies inside the dataset {ds.root}; leave --out out to write into "
            f"{ds.root}/mcap/ (listed in its manifest), or choose a folder outside it"
        )


def _one(ds: Dataset, episode: str, out: Path | None, overwrite: bool) -> Path:
    from karnet_data.export.mcap import write_episode_mcap
    from karnet_data.format.schema import MCAP_DIR
    from karnet_data.lineage.commit import check_content, refresh_derived

    if out is not None:
        return write_episode_mcap(ds, episode, out, overwrite=overwrite)
    check_content(ds)  # refuse before writing into a damaged dataset
    # the dataset's own derived view: replaced freely, like `export_dataset_mcap` does
    path = write_episode_mcap(ds, episode, ds.root / MCAP_DIR / f"{episode}.mcap", overwrite=True)
    refresh_derived(ds.root, check=False)
    return path


def _all(ds: Dataset, out: Path | None, overwrite: bool) -> list[Path]:
    from karnet_data.export.mcap import episode_ids, export_dataset_mcap, export_mcap_files

    with progress_bar("mcap", len(episode_ids(ds))) as advance:
        if out is None:
            return export_dataset_mcap(ds.root, on_episode=lambda e: advance(1, e))
        return export_mcap_files(ds, out, on_episode=lambda e: advance(1, e), overwrite=overwrite)
