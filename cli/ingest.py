"""`karnet ingest SOURCE`: build a versioned dataset from a source."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from .common import console, fails_cleanly, progress_bar

app = typer.Typer(help="Build a versioned dataset from a source.", no_args_is_help=True)

OUT = typer.Option(
    ..., "--out", "-o", help="Dataset folder to create (refused if it exists, see --overwrite)."
)
WORKERS = typer.Option(1, "--workers", "-j", min=1, help="Drives processed in parallel; output is identical.")
MCAP = typer.Option(
    False, "--mcap", help="Also write mcap/EPISODE.mcap for Foxglove (not part of the version id)."
)
OVERWRITE = typer.Option(
    False, "--overwrite", help="Replace an existing dataset at --out (only once the new one is complete)."
)


def run_build(
    source: Any,
    config: Any,
    out: Path,
    *,
    workers: int,
    overwrite: bool,
    expected_frames: int | None,
    mcap: bool = False,
) -> Any:
    """Build with a progress bar and print the summary; shared by every `ingest` command."""
    from karnet_data.build.pipeline import build_dataset, planned_recipe_id

    console.print(f"recipe [bold]{planned_recipe_id(source, config)[:16]}[/] -> {out}")
    with progress_bar("ingest", expected_frames) as advance:
        result = build_dataset(
            source,
            config,
            out,
            workers=workers,
            overwrite=overwrite,
            progress=lambda kind, n: advance(n, "") if kind == "frames" else None,
        )
    if mcap:
        from karnet_data.export.mcap import export_dataset_mcap

        with progress_bar("mcap", len(result.episodes)) as advance:
            export_dataset_mcap(result.path, on_episode=lambda *_: advance(1, ""))
    typer.echo(f"dataset:    {result.path}")
    typer.echo(f"version id: {result.version_id}")
    typer.echo(f"recipe id:  {result.recipe_id}")
    typer.echo(f"episodes:   {len(result.episodes)}, frames: {result.frames}")
    return result


@app.command()
@fails_cleanly
def highway(
    out: Path = OUT,
    episodes: int = typer.Option(12, min=1, help="Episodes (each a separate seeded rollout)."),
    steps: int = typer.Option(
        300, min=1, help="Camera frames per episode at --camera-hz (fewer if the ego crashes)."
    ),
    seed: int = typer.Option(
        0, help="Seed of the traffic, the autopilot's speed schedule and the sensor noise."
    ),
    env: str = typer.Option(
        "racetrack-v0", "--env", help="highway-env environment id (racetrack-v0 fills the nine classes)."
    ),
    view: str = typer.Option(
        "heading-up", help="heading-up (like a forward camera) or world (top-down, north up)."
    ),
    gnss_sigma_m: float = typer.Option(1.0, help="GNSS horizontal noise std in metres."),
    workers: int = WORKERS,
    overwrite: bool = OVERWRITE,
    mcap: bool = MCAP,
) -> None:
    """Simulate highway-env rollouts driven by its IDM/MOBIL autopilot and build a dataset.

    Needs no download. Each episode: a heading-up 256x256 camera at 20 Hz, a 100 Hz IMU, 1 Hz GNSS,
    steering, acceleration and speed at 50 Hz, all seeded; the first 3 s after reset are dropped.
    """
    from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource, highway_ingest_config
    from karnet_data.sources.highway.sensors import SensorConfig

    if view not in ("heading-up", "world"):
        raise typer.BadParameter("--view must be heading-up or world")
    config = HighwayConfig(
        env_id=env,
        episodes=episodes,
        steps=steps,
        seed=seed,
        view="heading_up" if view == "heading-up" else "world",
        sensors=SensorConfig(gnss_sigma_m=gnss_sigma_m),
    )
    ingest = highway_ingest_config(gnss_sigma_m)
    run_build(
        HighwaySource(config),
        ingest,
        out,
        workers=workers,
        overwrite=overwrite,
        expected_frames=episodes * steps,
        mcap=mcap,
    )
