"""The waypoint network: shapes, autoregression, branches, one-batch overfit; its stage and run folder."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
import torch

from karnet_data.format.dataset import open_dataset
from karnet_models.driving.waypoints import AutoRegressor, WaypointConfig, WaypointNet, waypoint_loss
from karnet_models.training.config import BEST_CHECKPOINT, LAST_CHECKPOINT, METRICS_FILE, TrainConfig
from karnet_models.training.stages import Runtime
from karnet_models.windows import Normaliser, StateForm, WindowDataset
from tests.karnet_models.tiny_dataset import EpisodeSpec, write_tiny_dataset

F = 8


def _net(seed: int = 0) -> WaypointNet:
    torch.manual_seed(seed)
    return WaypointNet(WaypointConfig(in_features=F))


def _observation(*, side: int, state: float) -> Any:
    """A closed-loop observation of 4 black frames, every state component `state`."""
    from karnet_models.experiment.closed_loop.policies import Observation

    rows = np.full((4, 4), state)
    return Observation(
        frames=[np.zeros((side, side), np.uint8)] * 4, t_ns=np.arange(4, dtype=np.int64), corrected=rows,
        predicted=rows, ego_corrected=rows, ego_predicted=rows, speed_mps=5.0, command=0, dt_s=0.05,
        expert_plan=np.zeros(5),
    )  # fmt: skip


def test_a_head_of_another_width_than_its_window_gives_is_refused_in_one_line() -> None:
    """A fused head reads the window's states: one trained on another window (or before features
    format 3, on the last state alone) is refused by name when the closed loop drives it."""
    from karnet_models.autoencoder import AutoencoderConfig
    from karnet_models.driving.policy import WaypointPolicy
    from karnet_models.errors import RunError
    from karnet_models.karnet import Fusion, KARNetConfig

    karnet = KARNetConfig(autoencoder=AutoencoderConfig(widths=(2, 4), image_size=16), fusion=Fusion.EARLY)
    old = WaypointNet(WaypointConfig(in_features=2 * 128 + 8, karnet=karnet))  # [l̂, l_t, s_t]: format 2
    normaliser = Normaliser(mean=(0.0,) * 8, std=(1.0,) * 8, state=StateForm.EGO)
    with pytest.raises(RunError, match=r"reads 264 features, .* gives 288; train the waypoints again"):
        WaypointPolicy(old, normaliser, name="old run").plan(_observation(side=16, state=0.0))


def test_the_network_predicts_two_waypoints_and_a_speed_per_window() -> None:
    waypoints, speed = _net()(torch.randn(5, F), torch.tensor([0, 1, 2, 3, 0]))
    assert waypoints.shape == (5, 2, 2) and speed.shape == (5,)


def test_waypoints_accumulate_bounded_steps_from_the_car() -> None:
    net = _net()
    z = torch.randn(6, F)
    branch = cast(AutoRegressor, net.branches[2])
    steps = branch.steps(z)  # (6, 2, 2)
    waypoints, _ = branch(z)
    assert torch.allclose(waypoints[:, 0], steps[:, 0])  # w_1 = w_0 + δw_1, w_0 = (0, 0)
    assert torch.allclose(waypoints[:, 1] - waypoints[:, 0], steps[:, 1])  # w_2 - w_1 = δw_2
    assert (steps.abs() <= torch.tensor([8.0, 4.0])).all()  # tanh x step_scale_m


def test_the_command_picks_its_branch() -> None:
    net = _net()
    z = torch.randn(4, F)
    for command in range(4):
        chosen, speed = net(z, torch.full((4,), command))
        own, own_speed = net.branches[command](z)  # identity scaling: z-scoring leaves z as it is
        assert torch.equal(chosen, own) and torch.equal(speed, own_speed)
    assert not torch.equal(net(z, torch.zeros(4))[0], net(z, torch.ones(4))[0])


def test_a_feature_constant_in_train_is_not_scaled_up_a_millionfold() -> None:
    net = _net()
    features = torch.randn(64, F, generator=torch.Generator().manual_seed(2))
    features[:, 0] = 0.5  # constant in train
    net.set_scaling(features)
    median = float(features.std(dim=0).median())
    assert float(net.feature_std[0]) == pytest.approx(0.1 * median)
    assert torch.equal(net.feature_std[1:], features.std(dim=0)[1:])


def test_one_batch_is_overfit() -> None:
    net = _net()
    generator = torch.Generator().manual_seed(1)
    z = torch.randn(16, F, generator=generator)
    command = torch.randint(0, 4, (16,), generator=generator)
    target = torch.cumsum(torch.rand(16, 2, 2, generator=generator) * torch.tensor([6.0, 1.0]), dim=1)
    speed = 4 + 8 * torch.rand(16, generator=generator)
    optimizer = torch.optim.Adam(net.head_parameters(), lr=3e-3)
    losses = []
    for _ in range(300):
        loss = waypoint_loss(net(z, command), target, speed)
        optimizer.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.03 * losses[0]  # from ~10 (m + m/s) to a few decimetres


@pytest.fixture(scope="module")
def targets_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # 1.0 s of targets is 20 frames: episodes long enough to leave windows with targets in both splits
    episodes = (
        EpisodeSpec("ep-000", (("train", 40),)),
        EpisodeSpec("ep-001", (("train", 40),)),
        EpisodeSpec("ep-002", (("validation", 36),)),
    )
    root = tmp_path_factory.mktemp("wp") / "dataset"
    return write_tiny_dataset(root, episodes, image_size=32, targets=True)


def test_windows_carry_their_last_frames_targets_and_skip_those_without(targets_data: Path) -> None:
    dataset = open_dataset(targets_data)
    normaliser = Normaliser.from_dataset(dataset)
    plain = WindowDataset(dataset, "train", window=4, normaliser=normaliser, images=False)
    windows = WindowDataset(dataset, "train", window=4, normaliser=normaliser, images=False, targets=True)
    assert windows.targets is not None
    # 1.0 s of targets = 20 frames: every train window ending within 20 frames of its episode's end goes
    assert 0 < len(windows) < len(plain)
    assert windows.targets.valid()[windows.starts + 3].all()
    item = windows[0]
    last = int(windows.starts[0]) + 3
    assert item["waypoints"].shape == (4,) and int(item["command"]) == int(windows.targets.command[last])
    np.testing.assert_allclose(item["waypoints"].numpy(), windows.targets.waypoints[last], rtol=1e-6)
    assert float(item["waypoints"][0]) > 0  # a straight drive at >= 10 m/s: x1 ahead of the car


def tiny_waypoint_run(data: Path, root: Path, steps: int = 3, state: StateForm = StateForm.PAPER) -> Path:
    """ae (1 step) -> karnet (1 step, `state` fused early) -> waypoints (`steps`) on 32 px frames; the
    waypoint run's folder."""
    from karnet_models.autoencoder import AutoencoderConfig
    from karnet_models.karnet import Fusion
    from karnet_models.training.stages import train_autoencoder, train_karnet
    from karnet_models.training.waypoints import train_waypoints

    one = TrainConfig(max_steps=1, epochs=None, batch_size=4)
    ae_config = AutoencoderConfig(widths=(2, 4, 8), latent_dim=16)
    train_autoencoder(data, root / "ae", train=one, model=ae_config, runtime=Runtime(device="cpu"))
    train_karnet(
        data, root / "karnet", ae=root / "ae", fusion=Fusion.EARLY, train=one, state=state,
        runtime=Runtime(device="cpu"),
    )  # fmt: skip
    wp = TrainConfig(max_steps=steps, epochs=None, batch_size=4)
    train_waypoints(data, root / "wp", karnet=root / "karnet", train=wp, device="cpu")
    return root / "wp"


def test_train_waypoints_writes_a_run_folder_and_loads_back(targets_data: Path, tmp_path: Path) -> None:
    from karnet_models.training.waypoints import WAYPOINTS_PICTURE, load_waypoint_net

    out = tiny_waypoint_run(targets_data, tmp_path)
    for name in ("config.json", "metrics.csv", "last.pt", "best.pt", "loss.png", WAYPOINTS_PICTURE):
        assert (out / name).is_file(), name
    record = json.loads((out / "config.json").read_text())
    assert record["stage"] == "waypoints" and record["parents"] == {"karnet": str(tmp_path / "karnet")}
    assert record["dataset"]["version_id"] == open_dataset(targets_data).version_id
    assert sum(1 for r in (out / "metrics.csv").read_text().splitlines()[1:] if ",train," in r) == 3
    net, _ = load_waypoint_net(out)
    assert net.features is not None and not net.training
    assert net.feature_std.ne(1.0).any()  # z-scored with the train features' statistics


def test_train_waypoints_needs_a_karnet_run(targets_data: Path, tmp_path: Path) -> None:
    from karnet_models.errors import RunError
    from karnet_models.training.waypoints import train_waypoints

    with pytest.raises(RunError, match="--karnet is required"):
        train_waypoints(targets_data, tmp_path / "wp", karnet=None, train=TrainConfig(max_steps=1))


def test_the_states_alone_baseline_trains_on_the_window_of_ekf_states_and_drives(
    targets_data: Path, tmp_path: Path
) -> None:
    """`train waypoints --state ego` without --karnet: the window's states only (T x 2S features, no frozen
    network), and the closed loop's policy drives it without reading a frame."""
    from typer.testing import CliRunner

    from karnet_cli.app import app
    from karnet_models.driving.policy import WaypointPolicy
    from karnet_models.features import FeatureInput
    from karnet_models.training.waypoints import load_waypoint_net

    out = tmp_path / "alone"
    args = ["train", "waypoints", "--data", str(targets_data), "--state", "ego", "--max-steps", "3",
            "--batch-size", "4", "--out", str(out)]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    net, config = load_waypoint_net(out)
    assert net.config.input is FeatureInput.EKF and net.features is None and net.config.in_features == 32
    assert config.data.normaliser.state is StateForm.EGO and config.parents == {}
    waypoints, speed = WaypointPolicy(net, config.data.normaliser).plan(_observation(side=7, state=1.0))
    assert waypoints.shape == (net.config.n_waypoints, 2) and np.isfinite(speed)
    both = CliRunner().invoke(app, [*args[:-2], "--karnet", str(tmp_path), "--out", str(tmp_path / "b")])
    assert both.exit_code != 0 and "leave it out with --karnet" in both.output


def test_a_fused_heads_state_branch_starts_as_the_states_alone_network() -> None:
    """Fused features [l̂, l_t, states]: with the full branches at zero and the state branches loaded from
    a states-alone network (the same scaling), the head predicts exactly what that network does."""
    from karnet_models.autoencoder import AutoencoderConfig
    from karnet_models.features import FeatureInput
    from karnet_models.karnet import Fusion, KARNetConfig

    karnet = KARNetConfig(autoencoder=AutoencoderConfig(latent_dim=16), fusion=Fusion.LATE)
    torch.manual_seed(0)
    fused = WaypointNet(WaypointConfig(in_features=32 + 32, karnet=karnet, state_branch=True))
    alone = WaypointNet(WaypointConfig(in_features=32, input=FeatureInput.EKF))
    features = torch.randn(50, 64) * 3 + 1
    fused.set_scaling(features)
    alone.set_scaling(features[:, 32:])
    with torch.no_grad():  # a trained states-alone network: not its fresh init
        for p in alone.parameters():
            p.add_(0.1 * torch.randn_like(p))
    fused.start_states_from(alone)
    command = torch.arange(50) % 4
    for got, want in zip(fused(features, command), alone(features[:, 32:], command), strict=True):
        torch.testing.assert_close(got, want)
    assert len(fused.head_parameters()) == 2 * len(alone.head_parameters())  # both sets train
    other = WaypointNet(WaypointConfig(in_features=32, input=FeatureInput.EKF, gru_hidden=32))
    other.set_scaling(features[:, 32:])
    with pytest.raises(ValueError, match="differs from the branch in gru_hidden"):
        fused.start_states_from(other)
    with pytest.raises(ValueError, match="scales its states otherwise"):
        alone.set_scaling(features[:, 32:] * 2)
        fused.start_states_from(alone)
    with pytest.raises(ValueError, match="needs the features of a KARNet that fuses the state"):
        WaypointConfig(in_features=32, karnet=KARNetConfig(fusion=Fusion.NONE), state_branch=True)


def _val_losses(run: Path) -> list[tuple[int, float]]:
    rows = (line.split(",") for line in (run / "metrics.csv").read_text().splitlines()[1:])
    return [(int(r[0]), float(r[3])) for r in rows if r[2] == "val"]


def test_train_waypoints_states_gives_the_fused_head_its_branch_and_refuses_a_mismatch(
    targets_data: Path, tmp_path: Path
) -> None:
    from typer.testing import CliRunner

    from karnet_cli.app import app
    from karnet_models.training.waypoints import load_waypoint_net

    tiny_waypoint_run(targets_data, tmp_path, state=StateForm.EGO)  # karnet: early fusion, ego state
    base = ["train", "waypoints", "--data", str(targets_data), "--max-steps", "3", "--batch-size", "4"]
    for form in ("ego", "paper"):
        alone = CliRunner().invoke(app, [*base, "--state", form, "--out", str(tmp_path / f"alone-{form}")])
        assert alone.exit_code == 0, alone.output
    fused = [*base, "--karnet", str(tmp_path / "karnet")]
    result = CliRunner().invoke(
        app, [*fused, "--states", str(tmp_path / "alone-ego"), "--out", str(tmp_path / "f")]
    )
    assert result.exit_code == 0, result.output
    net, config = load_waypoint_net(tmp_path / "f")
    assert net.config.state_branch and net.state_branches is not None
    assert config.parents == {"karnet": str(tmp_path / "karnet"), "states": str(tmp_path / "alone-ego")}
    # validated before its first step, the head is its states-alone start: the same validation loss
    val = {r: _val_losses(tmp_path / r) for r in ("f", "alone-ego")}
    assert val["f"][0][0] == 0 and val["f"][0][1] == pytest.approx(
        min(v for _, v in val["alone-ego"]), rel=1e-5
    )
    assert min(v for _, v in val["f"]) <= min(v for _, v in val["alone-ego"]) + 1e-6
    more = ["train", "waypoints", "--data", str(targets_data), "--max-steps", "3", "--batch-size", "4"]
    resumed = CliRunner().invoke(app, [*more, "--out", str(tmp_path / "f"), "--resume"])
    assert resumed.exit_code == 0, resumed.output  # the branch is the run's own: no --states again
    assert load_waypoint_net(tmp_path / "f")[0].state_branches is not None
    # cut off before its first checkpoint, then resumed with --karnet and no --states: the same start
    shutil.copytree(tmp_path / "f", tmp_path / "f2")
    for name in (LAST_CHECKPOINT, BEST_CHECKPOINT, METRICS_FILE):
        (tmp_path / "f2" / name).unlink()
    again = CliRunner().invoke(app, [*fused, "--out", str(tmp_path / "f2"), "--resume"])
    assert again.exit_code == 0, again.output
    assert load_waypoint_net(tmp_path / "f2")[1].parents["states"] == str(tmp_path / "alone-ego")
    assert _val_losses(tmp_path / "f2")[0] == pytest.approx(val["f"][0], rel=1e-6)
    wrong = CliRunner().invoke(
        app, [*fused, "--states", str(tmp_path / "alone-paper"), "--out", str(tmp_path / "g")]
    )
    assert wrong.exit_code != 0 and "it read paper states over 4 frames, this head ego" in wrong.output
    assert not (tmp_path / "g").exists()  # refused before any feature was computed
    fused_run = CliRunner().invoke(
        app, [*fused, "--states", str(tmp_path / "f"), "--out", str(tmp_path / "h")]
    )
    assert fused_run.exit_code != 0 and "not a states-alone run" in fused_run.output
    no_karnet = CliRunner().invoke(
        app, [*base, "--states", str(tmp_path / "alone-ego"), "--out", str(tmp_path / "i")]
    )
    assert no_karnet.exit_code != 0 and "pass the --karnet too" in no_karnet.output


def test_the_experiment_scores_each_fused_head_against_its_parts_on_the_test_windows(tmp_path: Path) -> None:
    """`reproduce`'s waypoint stage: the states alone, then every KARNet's head (a fused one's state
    branch from the states-alone run), each scored per test window; the pairs and the sentence."""
    from karnet_models.autoencoder import AutoencoderConfig
    from karnet_models.experiment.profiles import ExperimentConfig
    from karnet_models.experiment.reproduce import _Seed, _Stages, waypoint_results, world_name
    from karnet_models.karnet import Fusion
    from karnet_models.quality import mean_train_frame
    from karnet_models.training.stages import train_autoencoder, train_karnet

    episodes = tuple(
        EpisodeSpec(f"ep-{i:03d}", ((split, 40),))
        for i, split in enumerate(("train", "train", "validation", "test"))
    )
    data = write_tiny_dataset(tmp_path / "dataset", episodes, image_size=32, targets=True)
    one = TrainConfig(max_steps=1, epochs=None, batch_size=4)
    runs, cpu = tmp_path / "runs", Runtime(device="cpu")
    train_autoencoder(
        data, runs / "ae", train=one, model=AutoencoderConfig(widths=(2, 4, 8), latent_dim=16), runtime=cpu
    )
    for fusion in (Fusion.NONE, Fusion.LATE, Fusion.EARLY):
        run = runs / f"karnet-{world_name(fusion, StateForm.EGO)}"
        train_karnet(data, run, ae=runs / "ae", fusion=fusion, train=one, state=StateForm.EGO, runtime=cpu)
    config = ExperimentConfig(
        seeds=1,
        states=(StateForm.EGO,),
        waypoints=TrainConfig(max_steps=3, epochs=None, batch_size=4),
        bootstrap=20,
    )
    seed = _Seed(_Stages(0, config, data, runs, cpu, mean_train_frame(data, 32)))
    found = {}
    for name, source, _ in seed.waypoint_heads():  # in the jobs' order: the states alone first
        found[name], seed.waypoint_errors[name] = seed.stages.waypoint_head(name, source, None)
    assert set(found) == {"ekf_only_ego", "none", "late-ego", "early-ego"}
    windows = {len(e) for e in seed.waypoint_errors.values()}
    assert len(windows) == 1 and windows.pop() > 0  # every head on the same test windows
    for name, scores in found.items():
        assert scores["test_l1"] == pytest.approx(float(seed.waypoint_errors[name].mean()))
    fused = json.loads((runs / "waypoints-early-ego" / "config.json").read_text())
    assert fused["parents"]["states"] == str(runs / "waypoints-ekf_only_ego")
    assert "states" not in json.loads((runs / "waypoints-none" / "config.json").read_text())["parents"]
    results = waypoint_results([{"waypoints": found}], [seed], config)
    ego = results["ego"]
    assert set(ego["differences"]) == {
        f"{m}-ego vs {p}" for m in ("late", "early") for p in ("none", "ekf_only_ego")
    }
    assert ego["ekf_only_ego"]["test_l1_per_seed"] == [found["ekf_only_ego"]["test_l1"]]
    assert ego["sentence"].startswith("State `ego`: every fused waypoint head's test L1 at most its parts'")
