"""`karnet dataset info | verify`: look at and check a built dataset."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from .common import fails_cleanly

app = typer.Typer(help="Inspect, verify and compare datasets.", no_args_is_help=True)

DIR = typer.Argument(..., help="A dataset folder written by `karnet ingest`.")


@app.command()
@fails_cleanly
def info(
    root: Path = DIR, as_json: bool = typer.Option(False, "--json", help="Print one JSON object.")
) -> None:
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
    ekf = data["ekf"]
    if ekf.get("position_rmse_m") is not None:
        out.print(
            f"EKF vs truth: position RMSE {ekf['position_rmse_m']:.3f} m, speed RMSE {ekf['speed_rmse_mps']:.3f} m/s"
        )
    if data["dropped"]:
        out.print("dropped: " + ", ".join(f"{k} {v}" for k, v in data["dropped"].items() if v))


@app.command()
@fails_cleanly
def verify(root: Path = DIR) -> None:
    """Re-hash every file against the manifest; exit 1 naming each bad or missing file."""
    from karnet_data.format.dataset import open_dataset
    from karnet_data.lineage.manifest import verify as verify_files

    ds = open_dataset(root)
    problems = verify_files(root, ds.manifest)
    if problems:
        for line in problems:
            typer.echo(f"{root / line}", err=True)
        typer.echo(
            f"error: {root}: {len(problems)} problem(s); rebuild with `karnet dataset rebuild {root}`",
            err=True,
        )
        raise typer.Exit(1)
    typer.echo(f"ok: {len(ds.manifest['files'])} files match version {ds.version_id}")
