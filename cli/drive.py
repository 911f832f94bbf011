"""`karnet eval-drive`: closed-loop episodes in highway-env under a built-in policy or a trained model.

A thin shell over the experiment layer's closed loop (karnet_models.experiment.closed_loop): the
options, the policy they name (a trained one from karnet_models.driving, torch imported lazily, only for
--model) and what is printed.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from .common import fails_cleanly
from .options import MAX_SEED, AsJson, RouteM, TimeLimitS, TorchThreads, episode_workers

if TYPE_CHECKING:
    from karnet_models.experiment.closed_loop.policies import Policy


@fails_cleanly
def eval_drive(
    policy: Annotated[
        str | None,
        typer.Option(metavar="NAME", help="A built-in policy: expert, oracle, copycat or straight."),
    ] = None,
    model: Annotated[Path | None, typer.Option(help="The --out of `karnet train waypoints`.")] = None,
    episodes: Annotated[int, typer.Option(min=1, help="Episodes to drive.")] = 10,  # episodes.EVAL_EPISODES
    seed: Annotated[
        int, typer.Option(min=0, max=MAX_SEED, help="Seed of the episodes' traffic and sensor noise.")
    ] = 0,
    env: Annotated[
        str, typer.Option("--env", metavar="ID", help="highway-env environment id.")
    ] = "racetrack-v0",
    route_m: RouteM = 150.0,
    time_limit_s: TimeLimitS = 40.0,
    mcap: Annotated[
        Path | None,
        typer.Option(
            "--mcap", help="Write each episode to DIR/episode-K.mcap for Foxglove (not --policy expert)."
        ),
    ] = None,
    data: Annotated[
        str | None,
        typer.Option(
            "--data",
            metavar="DIR|URL",
            help="The dataset the model learned from: no evaluation episode may be one of its episodes.",
            show_default="the one --model recorded",
        ),
    ] = None,
    workers: Annotated[int | None, episode_workers("the episodes, driven side by side")] = None,
    threads: TorchThreads = 1,
    as_json: AsJson = False,
) -> None:
    """Route completion and infractions per km with 95 % intervals, distance and speed: the same seed, the
    same numbers. Evaluation seeds come from their own stream and are checked against the training
    episodes of the model's dataset; each episode starts at a random point of the track."""
    from karnet_data.errors import ConfigError
    from karnet_data.stages.frame_pool import available_cores
    from karnet_models.experiment.closed_loop.environment import DriveConfig
    from karnet_models.experiment.closed_loop.episodes import evaluate_policy
    from karnet_models.experiment.closed_loop.policies import BUILTIN_POLICIES

    if (policy is None) == (model is None):
        raise ConfigError(f"give exactly one of --policy {'|'.join(BUILTIN_POLICIES)} and --model RUN_FOLDER")
    if episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {episodes}")
    chosen: Policy
    if policy is not None:
        if policy not in BUILTIN_POLICIES:
            raise ConfigError(f"unknown --policy {policy!r}; choose one of {', '.join(BUILTIN_POLICIES)}")
        chosen = BUILTIN_POLICIES[policy]()
    elif model is not None:
        chosen, recorded = _model_policy(model)
        import torch  # imported by the model's policy already

        torch.set_num_threads(threads)  # each worker's too: the same arithmetic for any --workers
        data = data if data is not None else recorded
    if mcap is not None and chosen.autopilot:
        raise ConfigError(
            f"--mcap records a policy's decisions; --policy {policy} leaves the car to highway-env"
        )
    default = DriveConfig()
    highway = dataclasses.replace(default.highway, env_id=env)
    config = dataclasses.replace(default, highway=highway, route_m=route_m, time_limit_s=time_limit_s)
    start = time.perf_counter()
    report = evaluate_policy(
        chosen,
        config,
        seed=seed,
        episodes=episodes,
        dataset=data,
        mcap=mcap,
        workers=workers or available_cores(),
    )
    wall_s = time.perf_counter() - start
    if as_json:
        typer.echo(json.dumps(report, sort_keys=True))
    else:
        typer.echo(
            f"{chosen.name} on {env}: route completion {report['route_completion']:.3f} "
            f"[{report['route_completion_ci'][0]:.3f}, {report['route_completion_ci'][1]:.3f}], collisions/km "
            f"{report['collisions_per_km']:.2f}, offroad/km {report['offroad_per_km']:.2f}, distance "
            f"{report['distance_m']:.1f} m, speed {report['mean_speed_mps']:.2f} m/s ({episodes} episodes)"
        )
    typer.echo(f"({wall_s:.1f} s)", err=True)


def _model_policy(run: Path) -> tuple[Policy, str]:
    """The waypoint network of a `karnet train waypoints` run, its frozen KARNet and the PID; and the
    dataset it recorded."""
    from karnet_models.driving.policy import WaypointPolicy
    from karnet_models.training.waypoints import load_waypoint_net

    net, config = load_waypoint_net(run)
    return WaypointPolicy(net, config.data.normaliser, name=f"model {run.name}"), config.data.path
