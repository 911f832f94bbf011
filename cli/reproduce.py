"""`karnet reproduce`: the paper's comparison (no state / late / early fusion) in one command.

A thin shell over the experiment layer (karnet_models.experiment): `recipes` builds (or reuses) the
highway dataset, `reproduce` or `drive_table` trains and scores every model on it; here the options,
the progress bars and what is printed.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from .common import console, fails_cleanly

if TYPE_CHECKING:
    from rich.progress import TaskID

    from karnet_data.build.episode_cache import EpisodeCache
    from karnet_models.experiment.reproduce import Notify
    from karnet_models.experiment.reproduce import Progress as StageBars
    from karnet_models.training.loop import Progress as Event
    from karnet_models.training.stages import Runtime


@contextmanager
def stage_bars() -> Iterator[StageBars]:
    """One rich bar per training stage, each opened at its first step (when its total is known)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (
        TextColumn("{task.description:<28}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[message]}"),
    )
    with Progress(*columns, console=console) as bars:

        def progress(description: str) -> Callable[[Event], None]:
            task: TaskID | None = None

            def report(event: Event) -> None:
                nonlocal task
                if task is None:
                    task = bars.add_task(description, total=event.total, message="")
                bars.update(task, completed=event.step, message=f"loss {event.loss:.4f}")

            return report

        yield progress


@fails_cleanly
def reproduce(
    out: Path = typer.Option(
        ..., "--out", "-o", help="Folder for the dataset, the runs, report.md and results.json."
    ),
    quick: bool = typer.Option(
        False,
        "--quick",
        help="About 5 minutes on a 2-core CPU (--drive about 12, with DAgger; --rl and --data about 10):"
        " 64 px frames, short training, 1 seed (2 with --data).",
    ),
    standard: bool = typer.Option(
        False,
        "--standard",
        help="At most 90 minutes on a 2-core CPU: the --quick sizes trained longer, 3 seeds (--drive:"
        " --quick's models, 20 held-out episodes per policy, four DAgger rounds).",
    ),
    seeds: int | None = typer.Option(
        None,
        min=1,
        help="Seeds.",
        show_default="1 with --quick, 3 with --standard, else 5; with --data 2, 3 and 5",
    ),
    device: str = typer.Option("auto", metavar="<auto|cpu|cuda>", help="Where to run the models."),
    workers: int | None = typer.Option(
        None,
        "--workers",
        "-j",
        min=1,
        help="Processes for the dataset build, the training stages (side by side where they do not need "
        "each other) and the closed-loop episodes; the same numbers for any count.",
        show_default="the cores available",
    ),
    drive: bool = typer.Option(
        False,
        "--drive",
        help="The closed-loop table instead: KARNet none / late / early (ego and paper states) driving through"
        " the waypoint network and the PID in highway-env, beside the expert and straight baselines.",
    ),
    rl: bool = typer.Option(
        False,
        "--rl",
        help="The closed-loop table with reinforcement learning instead of DAgger: per cell TD3 from its"
        " waypoint network on the paper's reward, scored before and after (rl_by_state in results.json).",
    ),
    mcap: bool = typer.Option(
        False,
        "--mcap",
        help="With --drive: the best and the worst episode of each policy (seed 0) to"
        " OUT/mcap/POLICY/best.mcap and worst.mcap for Foxglove.",
    ),
    real: Path | None = typer.Option(
        None,
        "--data",
        metavar="DIR",
        help="The sim-to-real table instead, on this ingested dataset (your Udacity drives, say): KARNet"
        " without and with the IMU & GNSS state, trained on it alone and fine-tuned from the simulator.",
    ),
    pretrain: Path | None = typer.Option(
        None,
        "--pretrain-data",
        metavar="DIR",
        help="With --data: the simulated dataset to pretrain on (`karnet ingest highway --view front`).",
        show_default="the highway recipe of the profile seen by the forward camera, built in"
        " OUT/pretrain-data",
    ),
    threads: int = typer.Option(
        1,
        "--threads",
        min=1,
        help="CPU threads for torch. One is fastest for these small models on a 2-core machine: with two,"
        " every op waits for a thread another process holds (17x slower per step measured under load).",
    ),
) -> None:
    """The paper's comparison in one command: no EKF state, late fusion, early fusion.

    Builds (or reuses) the highway dataset, trains the autoencoder, KARNet with fusion none / late /
    early for both state forms (ego, paper) and a classifier on each, plus the baselines (EKF states
    alone per form, autoencoder latent alone, majority class), for every seed; scores all on the test
    split (balanced accuracy first) with paired bootstrap intervals between the modes, and writes
    OUT/report.md and OUT/results.json. Without --quick or --standard it runs the paper's settings
    (256 px, 10 epochs per stage, 5 seeds): sized for a GPU.

    With --data DIR: the paper's sim-to-real table on that dataset (transfer.<scratch|pretrained>.
    <images|images_state> in results.json), with the same easy answers; windows are seconds, so drives at
    any camera rate work.

    With --drive: per seed the autoencoder, KARNet per fusion mode and state form, the waypoint network
    on each frozen KARNet and closed-loop episodes of each (the same episodes for every policy), with
    route completion, collisions and offroad per km in OUT/report.md and OUT/results.json.

    A rerun with the same arguments reuses the dataset (same recipe id) and gives the same numbers on
    the CPU.
    """
    import torch

    from karnet_data.config import to_dict
    from karnet_data.stages.frame_pool import available_cores
    from karnet_models.experiment.recipes import dataset_for, drive_recipe, episode_cache, highway_recipe
    from karnet_models.training.stages import Runtime

    if quick and standard:
        raise typer.BadParameter("give --quick or --standard, not both")
    if device not in ("auto", "cpu", "cuda"):
        raise typer.BadParameter("--device must be auto, cpu or cuda")
    drive = drive or rl  # RL is driven in the closed-loop table's episodes
    if mcap and not drive:
        raise typer.BadParameter("--mcap records closed-loop episodes: give it with --drive")
    if pretrain is not None and real is None:
        raise typer.BadParameter("--pretrain-data is the sim side of --data: give --data too")
    if real is not None and drive:
        raise typer.BadParameter(
            "--data (the sim-to-real table) and --drive/--rl are separate tables: give one"
        )
    profile = "quick" if quick else "standard" if standard else "paper"
    torch.set_num_threads(threads)
    workers = workers or available_cores()
    if real is not None:
        _transfer(profile, seeds, real, pretrain, out, Runtime(device=device), workers)
        return
    data_config = drive_recipe(profile) if drive else highway_recipe(profile)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()

    notify = _notify
    cache = episode_cache(out) if drive and not rl else None  # DAgger's rounds rebuild its episodes
    data = dataset_for(data_config, out, notify, workers, cache=cache)
    runtime = Runtime(device=device)
    with stage_bars() as progress:
        if drive:
            episodes_mcap = out / "mcap" if mcap else None
            results = _drive_table(
                profile, seeds, data, out, runtime, notify, progress, episodes_mcap, rl, cache, workers
            )
            results["data"] = to_dict(data_config)
        else:
            results = _fusion_table(profile, seeds, data, out, runtime, notify, progress, workers)
            results["experiment"]["data"] = to_dict(data_config)  # the whole recipe, data and training
    results |= {"profile": profile, "threads": threads, "wall_time_s": round(time.perf_counter() - start, 1)}
    _report(results, out, drive)


def _fusion_table(
    profile: str,
    seeds: int | None,
    data: Path,
    out: Path,
    runtime: Runtime,
    notify: Notify,
    progress: StageBars,
    workers: int,  # processes training the stages side by side
) -> dict[str, Any]:
    """The fusion comparison of the profile (experiment.reproduce)."""
    from karnet_models.experiment.profiles import PROFILES
    from karnet_models.experiment.reproduce import run_experiment

    config = PROFILES[profile]
    if seeds is not None:
        config = dataclasses.replace(config, seeds=seeds)
    return run_experiment(
        config, data, out, runtime=runtime, notify=notify, progress=progress, workers=workers
    )


def _drive_table(
    profile: str,
    seeds: int | None,
    data: Path,
    out: Path,
    runtime: Runtime,
    notify: Notify,
    progress: StageBars,
    mcap: Path | None,
    rl: bool,
    cache: EpisodeCache | None,
    workers: int,  # processes driving the episodes
) -> dict[str, Any]:
    """`--drive`: the closed-loop table of the profile (experiment.drive_table); `--rl`: with RL from
    every cell instead of DAgger."""
    from karnet_models.experiment.drive_table import run_drive_experiment
    from karnet_models.experiment.profiles import DRIVE_PROFILES, RL_PROFILES
    from karnet_models.experiment.recipes import closed_loop_recipe

    config = DRIVE_PROFILES[profile]
    if rl:
        config = dataclasses.replace(config, rl=RL_PROFILES[profile], dagger_cells=())
    if seeds is not None:
        config = dataclasses.replace(config, seeds=seeds)
    drive = closed_loop_recipe()
    return run_drive_experiment(
        config, data, out, runtime=runtime, drive=drive, notify=notify, progress=progress, mcap=mcap,
        cache=cache, workers=workers,
    )  # fmt: skip


def _notify(message: str) -> None:
    console.print(f"[bold cyan]reproduce[/] {message}")


def _transfer(
    profile: str,
    seeds: int | None,
    real: Path,
    pretrain: Path | None,
    out: Path,
    runtime: Runtime,
    workers: int,
) -> None:
    """`--data`: the sim-to-real table (experiment.transfer) and its report."""
    from karnet_data.config import to_dict
    from karnet_data.format.dataset import open_dataset
    from karnet_models.experiment.profiles import TRANSFER_PROFILES
    from karnet_models.experiment.recipes import dataset_for, transfer_recipe
    from karnet_models.experiment.transfer import run_transfer
    from karnet_models.experiment.transfer_report import sentences, write_transfer_report

    config = TRANSFER_PROFILES[profile]
    if seeds is not None:
        config = dataclasses.replace(config, seeds=seeds)
    start = time.perf_counter()
    fps = open_dataset(real).info.fps  # a DatasetError names the folder before anything is built
    for data in (real, pretrain):
        if data is not None and out.resolve().is_relative_to(data.resolve()):
            raise typer.BadParameter(f"--out {out} lies inside the dataset {data}: give a folder outside it")
    out.mkdir(parents=True, exist_ok=True)
    recipe = transfer_recipe(profile, fps) if pretrain is None else None
    if recipe is not None:
        pretrain = dataset_for(recipe, out, _notify, workers, name="pretrain-data")
    assert pretrain is not None
    with stage_bars() as progress:
        results = run_transfer(
            config, real, pretrain, out, runtime=runtime, notify=_notify, progress=progress
        )
    if recipe is not None:
        results["pretrain_recipe"] = to_dict(recipe)
    results |= {"profile": profile, "wall_time_s": round(time.perf_counter() - start, 1)}
    report = write_transfer_report(results, out)
    for sentence in sentences(results):
        typer.echo(sentence)
    typer.echo(f"report: {report}")
    typer.echo(f"results: {out / 'results.json'} ({results['wall_time_s']} s)")


def _report(results: dict[str, Any], out: Path, drive: bool) -> None:
    """Write OUT/report.md and OUT/results.json; print the verdicts (or the table) and where they are."""
    from karnet_models.experiment.drive_report import TABLE, write_drive_report
    from karnet_models.experiment.report import write_report

    if drive:
        report = write_drive_report(results, out)
        typer.echo(results[TABLE])
    else:
        report = write_report(results, out)
        for comparison in results["comparison"].values():
            typer.echo(comparison["sentence"])
    typer.echo(f"report: {report}")
    typer.echo(f"results: {out / 'results.json'} ({results['wall_time_s']} s)")
