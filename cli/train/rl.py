"""`karnet train rl`: DDPG or TD3 on the frozen KARNet, thin over karnet_models.experiment.rl."""

from __future__ import annotations

import dataclasses
import enum
import json
from pathlib import Path
from typing import Annotated, Any

import typer

from ..common import console, fails_cleanly, progress_bar, status
from ..options import MAX_SEED, AsJson, DeviceName, EvalSeed, RouteM, TimeLimitS, TorchThreads, finite


class AlgoName(enum.StrEnum):
    """karnet_models.experiment.rl.Algo."""

    TD3 = "td3"
    DDPG = "ddpg"


class ResidualOnName(enum.StrEnum):
    """karnet_models.experiment.profiles.ResidualOn."""

    ALL = "all"
    SPEED = "speed"


@fails_cleanly
def train_rl(
    init: Annotated[
        Path,
        typer.Option("--init", help="The --out of `karnet train waypoints`: the actor's imitation start."),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the agent, its logs and rl.json.")],
    karnet: Annotated[
        Path | None,
        typer.Option("--karnet", help="The frozen KARNet; must be the one --init was trained on."),
    ] = None,
    algo: Annotated[AlgoName, typer.Option(help="Stable-Baselines3's TD3 or DDPG.")] = AlgoName.TD3,
    steps: Annotated[int, typer.Option(min=1, max=10**8, help="Environment steps of RL.")] = 20_000,
    seed: Annotated[int, typer.Option(min=0, max=MAX_SEED, help="Seed of the agent and its episodes.")] = 0,
    imitation_steps: Annotated[
        int, typer.Option(min=1, max=10**7, help="Steps the waypoint network drives to teach the actor.")
    ] = 400,
    critic_warmup: Annotated[
        int, typer.Option(min=0, max=10**8, help="RL steps during which only the critic learns.")
    ] = 1_000,
    batch_size: Annotated[int, typer.Option(min=1, max=65536, help="Batch size of each update.")] = 64,
    lr: Annotated[
        float, typer.Option(min=0.0, max=1.0, callback=finite(above=0.0), help="Learning rate.")
    ] = 1e-4,
    checkpoint_every: Annotated[
        int, typer.Option(min=1, max=10**8, help="Steps between checkpoints (last.zip, replay.pkl).")
    ] = 1_000,
    eval_episodes: Annotated[
        int, typer.Option(min=1, max=1000, help="Held-out episodes for the imitation policy and the agent.")
    ] = 10,
    eval_seed: EvalSeed = 0,
    route_m: RouteM = 150.0,
    time_limit_s: TimeLimitS = 40.0,
    envs: Annotated[
        int,
        typer.Option(
            min=1,
            max=64,
            help="Training environments side by side, a process each (SB3's SubprocVecEnv); each learning "
            "step takes a step in every one and makes one update.",
        ),
    ] = 1,
    residual: Annotated[
        float,
        typer.Option(
            min=0.0,
            max=2.0,
            help="0: the agent's action is the whole action (the paper). > 0: it is a correction added to "
            "the --init network's action, at most this much in the [-1, 1] action units (half that share "
            "of each component's range); the agent starts at a zero correction (residual policy learning).",
        ),
    ] = 0.0,
    residual_on: Annotated[
        ResidualOnName,
        typer.Option(
            help="What a --residual agent corrects: the whole action, or the target speed alone (the "
            "waypoints, so the steering, stay the --init network's)."
        ),
    ] = ResidualOnName.ALL,
    noise_sigma: Annotated[
        float,
        typer.Option(
            min=0.0, max=2.0, help="Std of the Gaussian exploration noise on the agent's [-1, 1] action."
        ),
    ] = 0.1,
    reward_scale: Annotated[
        float,
        typer.Option(
            min=0.0,
            max=1e6,
            callback=finite(above=0.0),
            help="The critic learns from the reward x this (~0.01 puts its targets near 1); the reward "
            "logged and reported is the paper's.",
        ),
    ] = 1.0,
    n_steps: Annotated[
        int, typer.Option(min=1, max=1000, help="The critic's targets: n-step returns when > 1.")
    ] = 1,
    device: Annotated[DeviceName, typer.Option(help="Where the agent learns.")] = DeviceName.AUTO,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue from OUT/last.zip and its replay buffer.")
    ] = False,
    threads: TorchThreads = 1,
    as_json: AsJson = False,
) -> None:
    """Reinforcement learning on the frozen KARNet, as the paper's last experiment: the action network
    (here SB3's actor: KARNet features -> two waypoints and a speed, through the PID) learns from the
    paper's reward in the closed loop.

    The actor first imitates the waypoint network of --init on the states it drives to (with --residual:
    the agent's action corrects that network's instead, from a zero correction), the critic then learns
    alone for --critic-warmup steps, then both. OUT/monitor.csv holds each training episode's
    reward and reward terms, OUT/tb/ TensorBoard's curves; OUT/rl.json the imitation policy ("before") and
    the agent ("after") on held-out episodes: reward and its terms, route completion, infractions per km,
    with 95 % intervals. Needs the `rl` extra (pip install -e ".\\[rl]").
    """
    import torch

    from karnet_data.errors import ConfigError
    from karnet_models.experiment.closed_loop.environment import DriveConfig
    from karnet_models.experiment.profiles import RlConfig
    from karnet_models.experiment.rl import train_rl
    from karnet_models.training.run_folder import read_run_config

    _require_sb3()
    recorded = read_run_config(init, flag="--init")
    if karnet is not None and Path(recorded.parents.get("karnet", "")).resolve() != karnet.resolve():
        raise ConfigError(
            f"--init {init} was trained on the KARNet {recorded.parents.get('karnet')}, not {karnet}"
        )
    config = RlConfig(
        algo=algo.value, steps=steps, seed=seed, imitation_steps=imitation_steps,
        critic_warmup=critic_warmup,
        batch_size=batch_size, learning_rate=lr, checkpoint_every=checkpoint_every,
        eval_episodes=eval_episodes, eval_seed=eval_seed, envs=envs, residual=residual, residual_on=residual_on.value,
        noise_sigma=noise_sigma, reward_scale=reward_scale, n_steps=n_steps,
    )  # fmt: skip
    drive = dataclasses.replace(DriveConfig(), route_m=route_m, time_limit_s=time_limit_s)
    torch.set_num_threads(threads)
    with progress_bar(f"train rl ({algo.value})", steps) as advance:
        done = 0

        def report(step: int, total: int) -> None:
            nonlocal done
            advance(step - done, "")
            done = step

        with status("train rl: imitation, then the agent's own episodes"):
            results = train_rl(
                config, init, out, drive=drive, device=device.value, resume=resume, progress=report
            )
    if as_json:
        typer.echo(json.dumps(_brief(results), sort_keys=True))
    else:
        for name in ("before", "after"):
            r = results[name]
            low, high = r["route_completion_ci"]
            typer.echo(
                f"{name:>6}: reward {r['reward_mean']:.1f} [{r['reward_ci'][0]:.1f}, {r['reward_ci'][1]:.1f}], "
                f"route completion {r['route_completion_mean']:.3f} [{low:.3f}, {high:.3f}], "
                f"infractions/km {_per_km(r['infractions_per_km_mean'])}"
            )
    console.print(f"[dim]{out / 'rl.json'}[/]")


def _per_km(value: float | None) -> str:
    return "n/a (no distance driven)" if value is None else f"{value:.2f}"


def _brief(results: dict[str, Any]) -> dict[str, Any]:
    return {k: ({kk: vv for kk, vv in v.items() if kk != "episodes"} if isinstance(v, dict) else v)
            for k, v in results.items()}  # fmt: skip


def _require_sb3() -> None:
    from karnet_data.errors import ConfigError

    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        raise ConfigError('karnet train rl needs Stable-Baselines3: pip install -e ".[rl]"') from None
