"""`karnet ingest highway | udacity | rosbag`: build a versioned dataset from a source."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import typer

from .common import console, fails_cleanly, progress_bar
from .help_text import App
from .options import (
    MAX_SEED,
    Attitude,
    AttitudeOpt,
    BagPaths,
    BuildThreads,
    BuildWorkers,
    Camera,
    DatasetOut,
    JoinGap,
    Mcap,
    Overwrite,
    RayAddress,
    RayTimeout,
    UseRay,
    View,
    choice,
    finite,
    metavar,
)

app = App(help="Build a versioned dataset from a source.", no_args_is_help=True)

SplitSeed = Annotated[
    int,
    typer.Option(
        "--seed", min=0, max=MAX_SEED, help="Seed of the train/validation/test assignment of drives."
    ),
]


def run_build(
    source: Any,
    config: Any,
    out: str,
    *,
    workers: int,
    overwrite: bool,
    expected_frames: int | None,
    threads: int | None = None,
    mcap: bool = False,
    inputs: list[Path] | None = None,
    ray: Any = None,
) -> Any:
    """Build with a progress bar and print the summary; shared by every `ingest` command."""
    from karnet_data.build.pipeline import build_dataset, planned_recipe_id
    from karnet_data.build.publish import Destination

    dest = Destination(out, overwrite=overwrite)  # a URL: checked now, built locally, uploaded at the end

    console.print(f"recipe [bold]{planned_recipe_id(source, config)[:16]}[/] -> {dest.where}")
    with progress_bar("ingest", expected_frames) as advance:
        result = build_dataset(
            source,
            config,
            dest.path,
            workers=workers,
            threads=threads,
            overwrite=overwrite,
            progress=lambda kind, n: advance(n, "") if kind == "frames" else None,
            inputs=inputs or [],  # --out must neither be, hold nor lie inside one of these
            ray=ray,
        )
    if mcap:
        from karnet_data.export.mcap import export_dataset_mcap

        with progress_bar("mcap", len(result.episodes)) as advance:
            export_dataset_mcap(result.path, on_episode=lambda *_: advance(1, ""))
    if (upload := dest.publish()) is not None:  # the manifest last: the commit point
        typer.echo(f"uploaded:   {upload.files} files, {upload.bytes / 1e6:.1f} MB in {upload.seconds:.1f} s")
    typer.echo(f"dataset:    {dest.where}")
    typer.echo(f"version id: {result.version_id}")
    typer.echo(f"recipe id:  {result.recipe_id}")
    typer.echo(f"episodes:   {len(result.episodes)}, frames: {result.frames}")
    from karnet_data.stages.plausible import describe

    if implausible := describe(_summed(e.counts for e in result.episodes)):
        typer.echo(f"dropped:    {implausible} (see meta/info.json repairs)")
    return result


def _summed(counts: Any) -> dict[str, int]:
    total: dict[str, int] = {}
    for one in counts:
        for key, value in one.items():
            total[key] = total.get(key, 0) + int(value)
    return total


@app.command()
@fails_cleanly
def highway(
    out: DatasetOut,
    episodes: Annotated[int, typer.Option(min=1, help="Episodes (each a separate seeded rollout).")] = 12,
    steps: Annotated[
        int, typer.Option(min=1, help="Camera frames per episode at --camera-hz (fewer if the ego crashes).")
    ] = 300,
    seed: Annotated[
        int,
        typer.Option(
            min=0,
            max=MAX_SEED,
            help="Seed of the traffic, the autopilot's speed schedule and the sensor noise.",
        ),
    ] = 0,
    env: Annotated[
        str,
        typer.Option(
            "--env", metavar="ID", help="highway-env environment id (racetrack-v0 fills the nine classes)."
        ),
    ] = "racetrack-v0",
    view: Annotated[
        View,
        typer.Option(
            parser=choice(View, "--view"),
            metavar=metavar(View),
            help="heading-up (top-down, the heading up), world (top-down, north up) or front (a pinhole "
            "camera on the car, looking ahead: road, lane markings, other cars, horizon and sky).",
        ),
    ] = View.HEADING_UP,
    camera_height_m: Annotated[
        float | None,
        typer.Option(
            min=0.2,
            max=10.0,
            help="--view front: the camera's height above the road in m.",
            show_default="1.5",
        ),
    ] = None,
    camera_pitch_deg: Annotated[
        float | None,
        typer.Option(
            min=0.0,
            max=20.0,
            help="--view front: the camera's downward pitch in degrees.",
            show_default="3.0",
        ),
    ] = None,
    camera_hfov_deg: Annotated[
        float | None,
        typer.Option(
            min=10.0,
            max=150.0,
            help="--view front: the horizontal (and, the frame square, vertical) field of view in degrees.",
            show_default="60.0",
        ),
    ] = None,
    start: Annotated[
        str | None,
        typer.Option(
            "--start",
            metavar="<track|env>",
            help="Where each episode starts: track = a random point of the road network (closed tracks: the "
            "episodes cover the whole loop), env = where highway-env puts the ego (open roads).",
            show_default="track on racetrack-*, env elsewhere",
        ),
    ] = None,
    gnss_sigma_m: Annotated[
        float, typer.Option(callback=finite(above=0.0), help="GNSS horizontal noise std in metres.")
    ] = 1.0,
    steering_impulse_rad: Annotated[
        float,
        typer.Option(
            min=0.0,
            max=0.5,
            help="Peak road-wheel angle in rad of steering pulses added to the autopilot's, so the "
            "data hold drifts and their recoveries (0: none; `karnet reproduce --drive` uses 0.25).",
        ),
    ] = 0.0,
    workers: BuildWorkers = 1,
    threads: BuildThreads = None,
    overwrite: Overwrite = False,
    mcap: Mcap = False,
    ray: UseRay = False,
    ray_address: RayAddress = None,
    ray_timeout_s: RayTimeout = 30.0,
) -> None:
    """Simulate highway-env rollouts driven by its IDM/MOBIL autopilot and build a dataset.

    Needs no download. Each episode: a heading-up 256x256 camera at 20 Hz, a 100 Hz IMU, 1 Hz GNSS and
    a 50 Hz speed report, all seeded, each sample stamped at the end of what it measures; the labels
    are the autopilot's decisions (at the camera rate) and plans; the first 3 s after reset are dropped.
    """
    from karnet_data.sources.highway.front_camera import FrontCameraConfig
    from karnet_data.sources.highway.rollout import (
        HighwayConfig,
        HighwaySource,
        highway_ingest_config,
        min_trainable_steps,
    )
    from karnet_data.sources.highway.sensors import SensorConfig

    if start is not None and start not in ("track", "env"):
        raise typer.BadParameter(f"--start {start!r}: choose track or env", param_hint="--start")
    camera = (camera_height_m, camera_pitch_deg, camera_hfov_deg)
    if any(value is not None for value in camera) and view is not View.FRONT:
        raise typer.BadParameter("the --camera-* options set the forward camera: add --view front")
    default = FrontCameraConfig()
    config = HighwayConfig(
        env_id=env,
        start=start or ("track" if env.startswith("racetrack") else "env"),  # type: ignore[arg-type]
        episodes=episodes,
        steps=steps,
        seed=seed,
        view={View.HEADING_UP: "heading_up", View.WORLD: "world", View.FRONT: "front"}[view],  # type: ignore[arg-type]
        front=FrontCameraConfig(
            height_m=default.height_m if camera_height_m is None else camera_height_m,
            pitch_deg=default.pitch_deg if camera_pitch_deg is None else camera_pitch_deg,
            hfov_deg=default.hfov_deg if camera_hfov_deg is None else camera_hfov_deg,
        )
        if view is View.FRONT
        else None,
        steering_impulse_rad=steering_impulse_rad,
        sensors=SensorConfig(gnss_sigma_m=gnss_sigma_m),
    )
    ingest = highway_ingest_config(gnss_sigma_m)
    if steps < (minimum := min_trainable_steps(config, ingest.split)):
        typer.echo(
            f"warning: --steps {steps} is below {minimum}: with {episodes} episode(s) some split holds no "
            f"training window of 4+1 frames; pass --steps {minimum} or more to train on this dataset",
            err=True,
        )
    run_build(
        HighwaySource(config),
        ingest,
        out,
        workers=workers,
        threads=threads,
        overwrite=overwrite,
        expected_frames=episodes * steps,
        mcap=mcap,
        ray=_ray(ray, ray_address, workers, ray_timeout_s),
    )


@app.command()
@fails_cleanly
def udacity(
    paths: BagPaths,
    out: DatasetOut,
    camera: Annotated[
        Camera,
        typer.Option("--camera", help="Which camera; left/center are swapped back in 2016-10-25* bags."),
    ] = Camera.CENTER,
    join_gap_s: JoinGap = 5.0,
    workers: BuildWorkers = 1,
    threads: BuildThreads = None,
    overwrite: Overwrite = False,
    seed: SplitSeed = 0,
    mcap: Mcap = False,
    attitude: AttitudeOpt = Attitude.GYRO,
    ray: UseRay = False,
    ray_address: RayAddress = None,
    ray_timeout_s: RayTimeout = 30.0,
) -> None:
    """Build a dataset from Udacity self-driving-car bags with the shipped topic map.

    Steering is the road-wheel angle (steering_wheel_angle / 14.8); acceleration is
    brake_info_report.accel_over_ground where present, else the smoothed derivative of the speed;
    GNSS /fix is preferred over /vehicle/gps/fix. Check bags first with `karnet inspect`.

    Bags of one folder form one drive (one episode) while each starts no later than --join-gap-s
    after the previous ones end: recordings split by size or sensor group are merged by time. A
    longer pause, or another folder, starts a new drive. Folders are searched recursively.
    """
    from karnet_data.sources.rosbag.udacity import UdacitySource

    source = UdacitySource(paths, camera=camera.value, join_gap_s=join_gap_s)
    # The CH03_002 sample's quaternion turns ENU into the body (measured: benchmarks/RESULTS.md).
    ekf = _ekf(attitude, orientation_frame="enu_to_body")
    _build(
        source,
        out,
        workers=workers,
        threads=threads,
        overwrite=overwrite,
        seed=seed,
        mcap=mcap,
        ekf=ekf,
        inputs=paths,
        ray=_ray(ray, ray_address, workers, ray_timeout_s),
    )


@app.command()
@fails_cleanly
def rosbag(
    paths: BagPaths,
    topics: Annotated[
        Path,
        typer.Option(
            "--topics", help="Topic map (TOML); `karnet inspect BAGS --topic-map` prints a starter."
        ),
    ],
    out: DatasetOut,
    camera: Annotated[
        str | None,
        typer.Option("--camera", metavar="NAME", help="A camera choice of the topic map, if it has any."),
    ] = None,
    join_gap_s: JoinGap = 5.0,
    workers: BuildWorkers = 1,
    threads: BuildThreads = None,
    overwrite: Overwrite = False,
    seed: SplitSeed = 0,
    mcap: Mcap = False,
    attitude: AttitudeOpt = Attitude.GYRO,
    ray: UseRay = False,
    ray_address: RayAddress = None,
    ray_timeout_s: RayTimeout = 30.0,
) -> None:
    """Build a dataset from any ROS bags that rosbags reads, through a topic map.

    The map names, per stream (camera, imu, gnss, steering, accel, speed), the topics in preference
    order and the message field paths; karnet_data/topic_maps/udacity.toml is a complete example.

    Bags of one folder form one drive (one episode) while each starts no later than --join-gap-s
    after the previous ones end: recordings split by size or sensor group are merged by time. A
    longer pause, or another folder, starts a new drive. Folders are searched recursively.
    """
    from karnet_data.sources.rosbag.source import RosbagSource
    from karnet_data.sources.rosbag.topic_map import load_topic_map

    topic_map = load_topic_map(topics)
    if camera is not None:
        topic_map = topic_map.with_camera(camera)
    source = RosbagSource(paths, topic_map, join_gap_s=join_gap_s)
    ekf = _ekf(attitude, orientation_frame="body_to_enu")  # the ROS convention
    inputs = [*paths, topics]
    _build(
        source,
        out,
        workers=workers,
        threads=threads,
        overwrite=overwrite,
        seed=seed,
        mcap=mcap,
        ekf=ekf,
        inputs=inputs,
        ray=_ray(ray, ray_address, workers, ray_timeout_s),
    )


def _ekf(attitude: Attitude, *, orientation_frame: Literal["body_to_enu", "enu_to_body"]) -> Any:
    from karnet_data.stages.ekf.config import EkfConfig

    if attitude is Attitude.GYRO:
        return EkfConfig()
    return EkfConfig(attitude="imu_orientation", orientation_frame=orientation_frame)


def _build(
    source: Any, out: str, *, workers: int, threads: int | None, overwrite: bool, seed: int, mcap: bool, ekf: Any,
    inputs: list[Path], ray: Any = None,
) -> None:  # fmt: skip
    import dataclasses

    from karnet_data.stages.recipe import IngestConfig
    from karnet_data.stages.splits import SplitConfig

    config = IngestConfig(split=dataclasses.replace(SplitConfig(), seed=seed), ekf=ekf)
    run_build(
        source, config, out, workers=workers, threads=threads, overwrite=overwrite, expected_frames=None, mcap=mcap,
        inputs=inputs, ray=ray,
    )  # fmt: skip


def _ray(ray: bool, address: str | None, workers: int, timeout_s: float) -> Any:
    """Where `--ray` / `--ray-address` run the drives, or None for the process pool."""
    if not (ray or address):
        return None
    from karnet_data.build.ray_runner import RayCluster

    return RayCluster(
        address=address, local_cpus=workers if workers > 1 else None, connect_timeout_s=timeout_s
    )
