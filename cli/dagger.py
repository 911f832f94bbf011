"""`karnet dagger`: the waypoint network trained by DAgger, the simulator's expert as its teacher.

A thin shell over the experiment layer (karnet_models.experiment.dagger): the options, the progress
bars, OUT/dagger.json and the per-round table printed at the end.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from .common import console, fails_cleanly
from .options import MAX_SEED, AsJson, EvalSeed, RouteM, TimeLimitS, TorchThreads, episode_workers, finite


@fails_cleanly
def dagger(
    karnet: Annotated[
        Path, typer.Option("--karnet", help="The --out of `karnet train karnet` (kept frozen).")
    ],
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Folder for the drive logs, each round's dataset and run.")
    ],
    data: Annotated[
        Path | None,
        typer.Option(
            "--data",
            help="The highway dataset of round 0 (behaviour cloning).",
            show_default="the one --karnet recorded",
        ),
    ] = None,
    rounds: Annotated[int, typer.Option(min=0, max=20, help="DAgger rounds after behaviour cloning.")] = 3,
    episodes: Annotated[int, typer.Option(min=1, max=1000, help="Drives recorded per round.")] = 6,
    expert_share: Annotated[
        float,
        typer.Option(
            min=0.0,
            max=1.0,
            callback=finite(at_least=0.0),
            help="Round 1's chance that the expert drives a decision (DAgger's beta).",
        ),
    ] = 0.5,
    decay: Annotated[
        float,
        typer.Option(
            min=0.0,
            max=1.0,
            callback=finite(at_least=0.0),
            help="Each later round's share: the last times this.",
        ),
    ] = 0.5,
    seed: Annotated[int, typer.Option(min=0, max=MAX_SEED, help="Seed of the rounds' drives.")] = 0,
    eval_episodes: Annotated[int, typer.Option(min=1, max=1000, help="Held-out episodes per round.")] = 10,
    round_eval_episodes: Annotated[
        int | None,
        typer.Option(
            min=1,
            max=1000,
            help="Score the rounds between cloning and the last on only the first N of the held-out"
            " episodes (a cheaper curve; cloning and the last round drive all). Default: all.",
        ),
    ] = None,
    eval_seed: EvalSeed = 0,
    max_steps: Annotated[
        int, typer.Option(min=1, max=10**7, help="Waypoint training steps per round (each from scratch).")
    ] = 600,
    batch_size: Annotated[int, typer.Option(min=1, max=65536, help="Waypoint training batch size.")] = 64,
    route_m: RouteM = 150.0,
    time_limit_s: TimeLimitS = 40.0,
    workers: Annotated[int | None, episode_workers("each round's drives and dataset build")] = None,
    device: Annotated[str, typer.Option(metavar="<auto|cpu|cuda>", help="Where to train.")] = "auto",
    mcap: Annotated[
        Path | None,
        typer.Option(
            "--mcap", help="Write the best and the worst evaluation episode of each round to DIR/round-NN/."
        ),
    ] = None,
    threads: TorchThreads = 1,
    as_json: AsJson = False,
) -> None:
    """Behaviour cloning, then DAgger rounds: drive the current policy (mixed with the expert), label
    every frame it reached with the expert's plan from there, add the drives to the dataset, retrain.

    Round 0 trains the waypoint network on --data; each round r drives the last round's policy on its
    own seeds, each decision the expert's with chance expert-share x decay^(r-1), writes each drive to
    OUT/logs (a source file like a bag), builds OUT/dataset-rNN from the base episodes and every log so
    far (`karnet dataset verify` and `rebuild --check` hold for it), trains OUT/waypoints-rNN from
    scratch and scores it on held-out episodes (route completion, infractions per km, 95 % intervals).
    Writes OUT/dagger.json; the same arguments give the same numbers on the CPU.
    """
    import torch

    from karnet_data.errors import ConfigError
    from karnet_data.files import write_text_atomically
    from karnet_data.stages.frame_pool import available_cores
    from karnet_models.experiment.closed_loop.environment import DriveConfig, EpisodeResult
    from karnet_models.experiment.closed_loop.episodes import record_extremes
    from karnet_models.experiment.closed_loop.policies import Policy
    from karnet_models.experiment.dagger import RESULTS_FILE, run_dagger
    from karnet_models.experiment.profiles import DaggerConfig
    from karnet_models.training.config import TrainConfig
    from karnet_models.training.run_folder import read_run_config

    from .reproduce import stage_bars

    if device not in ("auto", "cpu", "cuda"):
        raise ConfigError(f"--device must be auto, cpu or cuda, got {device!r}")
    recorded = read_run_config(karnet, flag="--karnet")
    base = data if data is not None else Path(recorded.data.path)
    train = TrainConfig(epochs=None, max_steps=max_steps, batch_size=batch_size, lr=1e-3, eval_every=100)
    config = DaggerConfig(
        rounds=rounds, episodes=episodes, expert_share=expert_share, decay=decay, seed=seed,
        eval_episodes=eval_episodes, eval_seed=eval_seed, round_eval_episodes=round_eval_episodes,
        waypoints=train, workers=workers or available_cores(),
    )  # fmt: skip
    drive = dataclasses.replace(DriveConfig(), route_m=route_m, time_limit_s=time_limit_s)
    start = time.perf_counter()

    def notify(message: str) -> None:
        console.print(f"[bold cyan]dagger[/] {message}")

    def extremes(r: int, policy: Policy, episodes: list[EpisodeResult], closed_loop: DriveConfig) -> None:
        if mcap is not None:
            record_extremes(policy, closed_loop, episodes, mcap / f"round-{r:02d}")

    torch.set_num_threads(threads)
    with stage_bars() as progress:
        results = run_dagger(
            config, base, karnet, out, drive=drive, device=device, notify=notify, progress=progress,
            on_round=extremes,
        )  # fmt: skip
    results["wall_time_s"] = round(time.perf_counter() - start, 1)
    write_text_atomically(out / RESULTS_FILE, json.dumps(results, indent=1, sort_keys=True) + "\n")
    if as_json:
        typer.echo(json.dumps(results, sort_keys=True))
    else:
        typer.echo(_table(results["rounds"]))
    typer.echo(f"({results['wall_time_s']:.1f} s; {out / RESULTS_FILE})", err=True)


def _table(rounds: list[dict[str, Any]]) -> str:
    lines = [
        "round  expert share  frames  episodes  route completion [95 %]   infractions/km  minus round 0 [95 %]"
    ]
    for r in rounds:
        low, high = r["route_completion_ci"]
        diff = r.get("minus_cloning")  # on the round's episodes
        paired = f"{diff['difference']:+.3f} [{diff['low']:+.3f}, {diff['high']:+.3f}]" if diff else ""
        lines.append(
            f"{r['round']:>5}  {r['expert_share']:>12.3f}  {r['frames']:>6}  {len(r['records']):>8}  "
            f"{r['route_completion']:.3f} [{low:.3f}, {high:.3f}]  {r['infractions_per_km']:>14.2f}  {paired}"
        )
    return "\n".join(lines)
