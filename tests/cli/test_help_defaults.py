"""Help that cannot drift: every default a command shows is the default of the code it runs.

A shown default is an option's `[default: X]`: the click parameter's default, or its `show_default`
text for the options that default to None so that `--resume` can fill them (a default in the help's
prose is refused by tests/cli/test_help_reads_well.py). Each is compared with the config dataclass field
(or library signature) it comes from; an option that shows a default not listed here fails until it is.
"""

from __future__ import annotations

import enum
import inspect
import os
import re
import subprocess
import sys
from collections.abc import Callable
from typing import Any

import pytest
from typer.testing import CliRunner

from karnet_cli import options
from karnet_cli import train as train_cli
from karnet_cli.app import app
from tests.cli.command_tree import ROOT, commands


def default_of(func: Callable[..., Any], name: str) -> Any:
    return inspect.signature(func).parameters[name].default


def described(words: str, default: Any) -> Any:
    """What an option shows for a library default of None: `words`, which say what None does there."""
    return words if default is None else default


def expected_defaults() -> dict[tuple[str, str], Any]:
    """(command, parameter) -> the library default the command must show."""
    from karnet_data.build.pipeline import build_dataset
    from karnet_data.build.ray_runner import RayCluster
    from karnet_data.build.rebuild import rebuild
    from karnet_data.export.sheet import write_sheet
    from karnet_data.sources.highway.front_camera import FrontCameraConfig
    from karnet_data.sources.highway.rollout import HighwayConfig
    from karnet_data.sources.highway.sensors import SensorConfig
    from karnet_data.sources.rosbag.inspect import inspect_bags
    from karnet_data.sources.rosbag.source import RosbagSource
    from karnet_data.sources.rosbag.udacity import UdacitySource
    from karnet_data.stages.ekf.config import EkfConfig
    from karnet_data.stages.splits import SplitConfig
    from karnet_models.autoencoder import PAPER_WIDTHS, AutoencoderConfig
    from karnet_models.classifier import ClassifierConfig
    from karnet_models.evaluate import evaluate_classifier, evaluate_world_model
    from karnet_models.experiment.closed_loop.environment import DriveConfig
    from karnet_models.experiment.closed_loop.episodes import EVAL_EPISODES, EVAL_SEED
    from karnet_models.experiment.profiles import (
        THREADS,
        TRANSFER_PAPER,
        TRANSFER_QUICK,
        TRANSFER_STANDARD,
        DaggerConfig,
        RlConfig,
    )
    from karnet_models.experiment.reproduce import QUICK, STANDARD, ExperimentConfig
    from karnet_models.karnet import KARNetConfig
    from karnet_models.training.config import HEAD_WEIGHT_DECAY, TrainConfig
    from karnet_models.training.registry import KARNET_RECONSTRUCTION_WEIGHT
    from karnet_models.training.stages import Runtime
    from karnet_models.world_model import HORIZONS

    highway, train, runtime = HighwayConfig(), TrainConfig(), Runtime()
    dagger, rl = DaggerConfig(), RlConfig()
    build_workers = default_of(build_dataset, "workers")
    attitude = EkfConfig().attitude.replace("_", "-")
    expected: dict[tuple[str, str], Any] = {
        ("ingest highway", "episodes"): highway.episodes,
        ("ingest highway", "steps"): highway.steps,
        ("ingest highway", "seed"): highway.seed,
        ("ingest highway", "env"): highway.env_id,
        ("ingest highway", "view"): highway.view.replace("_", "-"),
        ("ingest highway", "gnss_sigma_m"): SensorConfig().gnss_sigma_m,
        ("ingest highway", "steering_impulse_rad"): highway.steering_impulse_rad,
        ("ingest highway", "workers"): build_workers,
        ("ingest udacity", "camera"): default_of(UdacitySource, "camera"),
        ("ingest udacity", "join_gap_s"): default_of(UdacitySource, "join_gap_s"),
        ("dataset show", "episode"): "the first episode",  # the command's first_episode(ds)
        ("ingest rosbag", "join_gap_s"): default_of(RosbagSource, "join_gap_s"),
        ("inspect", "join_gap_s"): default_of(inspect_bags, "join_gap_s"),
        ("dataset rebuild", "workers"): default_of(rebuild, "workers"),
        ("dataset rebuild", "sources"): described(
            "the folder that holds DIR, and the folders below it", default_of(rebuild, "sources")
        ),
        ("dataset show", "frames"): default_of(write_sheet, "frames"),
        ("eval-classifier", "split"): default_of(evaluate_classifier, "split"),
        ("eval-classifier", "batch_size"): default_of(evaluate_classifier, "batch_size"),
        ("eval-classifier", "device"): runtime.device,
        ("eval-classifier", "workers"): runtime.workers,
        ("reproduce", "seeds"): (
            f"{QUICK.seeds} with --quick, {STANDARD.seeds} with --standard, else {ExperimentConfig().seeds}; "
            f"with --data {TRANSFER_QUICK.seeds}, {TRANSFER_STANDARD.seeds} and {TRANSFER_PAPER.seeds}"
        ),
        ("reproduce", "pretrain"): described(
            "the highway recipe of the profile seen by the forward camera, built in OUT/pretrain-data", None
        ),
        ("reproduce", "device"): runtime.device,
        ("reproduce", "workers"): "the cores available",  # side_by_side.available_cores
        ("reproduce", "threads"): THREADS,
        ("train karnet", "fusion"): KARNetConfig().fusion,
        ("train karnet", "state"): KARNetConfig().state,
        ("train karnet", "predict"): KARNetConfig().predict,
        ("train karnet", "horizon"): train.horizon,
        ("train karnet", "latent_loss"): "latent-loss" if train.latent_loss else "pixel-loss",
        ("train karnet", "relative_loss"): "relative-loss" if train.relative_loss else "plain-loss",
        ("train karnet", "freeze_autoencoder"): "freeze-autoencoder"
        if train.freeze_autoencoder
        else "train-autoencoder",
        (
            "train karnet",
            "reconstruction_weight",
        ): f"{KARNET_RECONSTRUCTION_WEIGHT:g} for a fresh run, 0 when frozen",
        ("ingest highway", "camera_height_m"): FrontCameraConfig().height_m,
        ("ingest highway", "camera_pitch_deg"): FrontCameraConfig().pitch_deg,
        ("ingest highway", "camera_hfov_deg"): FrontCameraConfig().hfov_deg,
        ("eval-world-model", "split"): default_of(evaluate_world_model, "split"),
        ("eval-world-model", "horizons"): ",".join(map(str, HORIZONS)),
        ("eval-world-model", "context"): default_of(evaluate_world_model, "context"),
        ("eval-world-model", "max_windows"): "all",
        ("eval-world-model", "device"): default_of(evaluate_world_model, "device"),
        ("train ae", "image_size"): AutoencoderConfig().image_size,
        (
            "train ae",
            "widths",
        ): f"the paper's {','.join(map(str, PAPER_WIDTHS))}, its last ones at smaller sizes",
        ("train ae", "latent"): AutoencoderConfig().latent,
        ("train ae", "mean_offset"): "mean-offset" if AutoencoderConfig().mean_offset else "no-mean-offset",
        ("train classifier", "input"): ClassifierConfig().input,
        ("train classifier", "class_weights"): ClassifierConfig().class_weights,
        ("train classifier", "label_ahead_s"): ClassifierConfig().label_ahead_s,
        ("train classifier", "eval_every"): described("one at the end of every epoch", train.eval_every),
        ("train classifier", "weight_decay"): HEAD_WEIGHT_DECAY,
        ("ingest highway", "start"): f"{highway.start} on racetrack-*, env elsewhere",
        ("eval-drive", "episodes"): EVAL_EPISODES,
        ("eval-drive", "seed"): EVAL_SEED,
        ("eval-drive", "env"): DriveConfig().highway.env_id,
        ("eval-drive", "route_m"): DriveConfig().route_m,
        ("eval-drive", "time_limit_s"): DriveConfig().time_limit_s,
        ("eval-drive", "data"): "the one --model recorded",  # read from the model's run folder
        ("eval-drive", "workers"): "the cores available",  # side_by_side.available_cores
        ("eval-drive", "threads"): THREADS,
        ("dagger", "data"): "the one --karnet recorded",
        ("dagger", "rounds"): dagger.rounds,
        ("dagger", "episodes"): dagger.episodes,
        ("dagger", "expert_share"): dagger.expert_share,
        ("dagger", "decay"): dagger.decay,
        ("dagger", "seed"): dagger.seed,
        ("dagger", "eval_episodes"): dagger.eval_episodes,
        ("dagger", "eval_seed"): dagger.eval_seed,
        ("dagger", "max_steps"): dagger.waypoints.max_steps,
        ("dagger", "batch_size"): dagger.waypoints.batch_size,
        ("dagger", "workers"): "the cores available",
        ("dagger", "device"): runtime.device,
        ("dagger", "threads"): THREADS,
        ("train rl", "algo"): rl.algo,
        ("train rl", "steps"): rl.steps,
        ("train rl", "residual"): rl.residual,
        ("train rl", "residual_on"): rl.residual_on,
        ("train rl", "noise_sigma"): rl.noise_sigma,
        ("train rl", "reward_scale"): rl.reward_scale,
        ("train rl", "n_steps"): rl.n_steps,
        ("train rl", "seed"): rl.seed,
        ("train rl", "imitation_steps"): rl.imitation_steps,
        ("train rl", "critic_warmup"): rl.critic_warmup,
        ("train rl", "batch_size"): rl.batch_size,
        ("train rl", "lr"): rl.learning_rate,
        ("train rl", "checkpoint_every"): rl.checkpoint_every,
        ("train rl", "eval_episodes"): rl.eval_episodes,
        ("train rl", "eval_seed"): rl.eval_seed,
        ("train rl", "envs"): rl.envs,
        ("train rl", "route_m"): DriveConfig().route_m,
        ("train rl", "time_limit_s"): DriveConfig().time_limit_s,
        ("train rl", "device"): runtime.device,
        ("train rl", "threads"): THREADS,
        ("dagger", "route_m"): DriveConfig().route_m,
        ("dagger", "time_limit_s"): DriveConfig().time_limit_s,
    }
    for command in ("ingest highway", "ingest udacity", "ingest rosbag"):
        # frame_pool.threads_per_worker, what build_dataset's threads=None means
        expected[(command, "threads")] = "the cores available to the process divided among --workers"
        expected[(command, "ray_timeout_s")] = RayCluster().connect_timeout_s
    for command in ("ingest udacity", "ingest rosbag"):
        expected |= {
            (command, "workers"): build_workers,
            (command, "seed"): SplitConfig().seed,
            (command, "attitude"): attitude,
        }
    for stage in ("ae", "karnet", "classifier"):
        command = f"train {stage}"
        expected |= {
            (command, "epochs"): f"{train.epochs}, or none with --max-steps",
            (command, "batch_size"): train.batch_size,
            (command, "lr"): train.lr,
            (command, "seed"): train.seed,
            (command, "checkpoint_every"): train.checkpoint_every,
            (command, "device"): runtime.device,
            (command, "workers"): runtime.workers,
        }
        if stage != "classifier":
            expected[(command, "loss")] = train.loss
        if stage != "ae":
            expected[(command, "window")] = train.window
    expected |= {
        ("train waypoints", option): value
        for (command, option), value in expected.items()
        if command == "train classifier"
        and option not in ("workers", "input", "class_weights", "label_ahead_s", "eval_every", "weight_decay")
    }  # the waypoint stage: the classifier's training options, without its loader workers and inputs
    return expected


def shown_defaults() -> dict[tuple[str, str], Any]:
    shown: dict[tuple[str, str], Any] = {}
    for path, command in commands():
        for param in command.params:
            if param.name == "help" or (getattr(param, "is_flag", False) and param.default is False):
                continue  # off switches show no value
            if param.default is not None and not param.required:
                shown[(path, str(param.name))] = param.default
            elif isinstance(getattr(param, "show_default", None), str):
                shown[(path, str(param.name))] = getattr(param, "show_default")  # noqa: B009
    return shown


def same(shown: Any, expected: Any) -> bool:
    shown = shown.value if isinstance(shown, enum.Enum) else shown
    expected = expected.value if isinstance(expected, enum.Enum) else expected
    if isinstance(expected, float):
        return float(shown) == expected
    if isinstance(expected, int):
        return int(shown) == expected
    return str(shown) == str(expected)


def test_every_shown_default_is_the_library_default() -> None:
    expected, shown = expected_defaults(), shown_defaults()
    unknown = sorted(set(shown) - set(expected))
    assert not unknown, f"defaults shown but not tied to a library default (add them above): {unknown}"
    assert sorted(set(expected) - set(shown)) == [], "options listed above that no command shows"
    wrong = {key: (shown[key], expected[key]) for key in expected if not same(shown[key], expected[key])}
    assert wrong == {}, "(command, option): (shown, library default)"


def test_the_highway_help_states_the_recipe_it_runs() -> None:
    from karnet_data.sources.highway.rollout import HighwayConfig

    config, text = HighwayConfig(), " ".join((ROOT.commands["ingest"].commands["highway"].help or "").split())  # type: ignore[attr-defined]
    sensors = config.sensors
    for phrase in (
        f"{config.image_px}x{config.image_px} camera at {config.camera_hz} Hz",
        f"a {config.sim_hz} Hz IMU",
        f"{sensors.gnss_hz:g} Hz GNSS",
        f"{sensors.can_hz} Hz speed report",
        f"the first {config.warmup_s:g} s after reset are dropped",
    ):
        assert phrase in text


@pytest.mark.parametrize(
    ("mirror", "library"),
    [
        (options.FusionName, "karnet_models.karnet:Fusion"),
        (options.InputName, "karnet_models.classifier:ClassifierInput"),
        (train_cli.ClassWeightsName, "karnet_models.metrics:ClassWeights"),
        (options.LossName, "karnet_models.losses:Loss"),
    ],
)
def test_the_option_enums_hold_the_library_values(mirror: type[enum.Enum], library: str) -> None:
    import importlib

    module, name = library.split(":")
    original: type[enum.Enum] = getattr(importlib.import_module(module), name)
    assert [m.value for m in mirror] == [m.value for m in original]


@pytest.mark.parametrize("path", [path for path, _ in commands()])
def test_the_rendered_help_keeps_every_bracket(path: str) -> None:
    """Rich reads `[text]` as markup and drops it: `karnet = [a, b];` once showed as `karnet = ;`."""
    result = CliRunner().invoke(app, [*path.split(), "--help"], env={"COLUMNS": "400"})
    assert result.exit_code == 0, result.output
    assert "karnet = ;" not in result.stdout
    command = dict(commands())[path]
    texts = [command.help or "", *(getattr(p, "help", None) or "" for p in command.params)]
    for bracket in re.findall(r"\[[^\]]*\]", " ".join(texts)):
        assert bracket.replace("\\[", "[") in result.stdout.replace("\\[", "["), bracket


def test_the_cli_imports_no_library_config_so_help_stays_instant() -> None:
    """Why the defaults above are literals tied by this test, not read from the dataclasses at import."""
    code = "import sys, karnet_cli.app; print(sorted({'torch', 'pyarrow'} & set(sys.modules)))"
    shown = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=os.environ
    )
    assert shown.stdout.strip() == "[]"
