"""The waypoint network: four command branches on a frozen KARNet's `[l̂_{t+1}, l_t]` (the authors'
AutoRegressorBranchNet, HemuManju/karnet way-point-predictor, src/architectures/nets.py).

Each branch (one per `stages.targets.Command`):
    h_0     = MLP(z)                       z: the z-scored features, MLP F -> 128 -> 64 (ReLU)
    h_i     = GRUCell(w_{i-1} / scale, h_{i-1})      w_0 = (0, 0), the car
    δw_i    = scale · tanh(Linear(h_i))    scale = `step_scale_m` (x forward, y left), metres
    w_i     = w_{i-1} + δw_i               in the car's frame, i = 1 .. n_waypoints
    speed   = speed_scale_mps · MLP_s(z)   the target speed (the authors' speed branch)
The authors' head emitted the waypoint itself through tanh; here tanh bounds each step, so the
scale is the largest distance one horizon (0.5 s) can cover: 8 m forward (16 m/s) and 4 m sideways.
The command picks the branch; every branch runs on the batch and the chosen one is gathered.
With `state_branch` (a KARNet that fuses the state), four more branches read the window's states alone
and the output is theirs plus the full branches', whose last layers start at zero: the head starts as the
states-alone model (`train waypoints --states RUN` loads a trained one) and the images add what the states
cannot say (as `classifier.ActionClassifier`; without it the fused heads' validation L1 sat above the
states alone's: 0.74-1.03 against 0.70-0.78 over drive-standard's seeds and modes).

Loss (the authors'): L1 on the waypoints (metres) plus L1 on the speed (m/s), summed.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from karnet_data.stages.targets import WAYPOINT_HORIZONS_S, Command
from karnet_models.features import FeatureInput, FrozenFeatures, mlp, robust_scaling, sees_state
from karnet_models.karnet import KARNet, KARNetConfig

NUM_COMMANDS = len(Command)


@dataclass(frozen=True, kw_only=True)
class WaypointConfig:
    in_features: int = 256  # 2 x the KARNet latent [l̂_{t+1}, l_t], + T x 2S states where it fuses them
    hidden: int = 128  # the branch MLP's inner width
    gru_hidden: int = 64  # the authors' gru_hidden_size
    n_waypoints: int = len(WAYPOINT_HORIZONS_S)
    step_scale_m: tuple[float, float] = (8.0, 4.0)  # the largest (forward, left) step between waypoints
    speed_scale_mps: float = 10.0
    speed_weight: float = 1.0  # of the speed's L1 term
    karnet: KARNetConfig | None = None  # the frozen feature network (None: features given directly)
    # what the branches read: `karnet`'s features, or `ekf`, the window's states alone (the baseline that
    # tells what the images add; no frozen network)
    input: FeatureInput = FeatureInput.KARNET
    # a states-alone branch beside the full one (only where the KARNet fuses the state); off by default:
    # the closed-loop tables drive the plain heads (the fused heads that read the states more drive worse)
    state_branch: bool = False

    def __post_init__(self) -> None:
        if self.input is FeatureInput.LATENT:
            raise ValueError("the waypoint network reads `karnet` or `ekf` features")
        if self.state_branch and not state_width(self):
            raise ValueError("a state branch needs the features of a KARNet that fuses the state")


class AutoRegressor(nn.Module):
    """One branch: features -> n_waypoints cumulative waypoints (B, n, 2) and a speed (B,)."""

    def __init__(self, config: WaypointConfig) -> None:
        super().__init__()
        self.config = config
        self.initial = mlp((config.in_features, config.hidden, config.gru_hidden))
        self.gru = nn.GRUCell(2, config.gru_hidden)
        self.step = nn.Linear(config.gru_hidden, 2)
        self.speed = mlp((config.in_features, config.hidden, 1))
        self.scale: Tensor
        self.register_buffer("scale", torch.tensor(config.step_scale_m, dtype=torch.float32))

    def steps(self, features: Tensor) -> Tensor:
        """(B, F) -> (B, n, 2) the steps δw_i (metres)."""
        h = torch.tanh(self.initial(features))  # (B, 64): the GRU state, in its range
        w = features.new_zeros(len(features), 2)  # w_0: the car
        out = []
        for _ in range(self.config.n_waypoints):
            h = self.gru(w / self.scale, h)
            delta = self.scale * torch.tanh(self.step(h))  # (B, 2)
            out.append(delta)
            w = w + delta
        return torch.stack(out, dim=1)

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor]:
        waypoints = torch.cumsum(self.steps(features), dim=1)  # w_i = w_{i-1} + δw_i
        speed = self.config.speed_scale_mps * self.speed(features)[:, 0]
        return waypoints, speed

    def start_at_zero(self) -> None:
        """Zero steps and speed until trained: the branch adds nothing to another's output at first."""
        last = self.speed[-1]
        assert isinstance(last, nn.Linear)
        for layer in (self.step, last):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)


def state_width(config: WaypointConfig) -> int:
    """How many of the features are the fused window's states: the trailing T x [s^c, s^p] of
    `features.with_state` (0 for a KARNet that fuses none, and for the `ekf` input, which is all states)."""
    if config.input is not FeatureInput.KARNET or config.karnet is None or not sees_state(config.karnet):
        return 0
    return config.in_features - 2 * config.karnet.autoencoder.latent_dim


class WaypointNet(nn.Module):
    """The frozen KARNet (`features`, always in eval mode; None: features come precomputed) and the four
    branches. Features are z-scored with the train split's mean and std (buffers, in the checkpoint)."""

    def __init__(self, config: WaypointConfig) -> None:
        super().__init__()
        self.config = config
        self.features = KARNet(config.karnet) if config.karnet is not None else None
        if self.features is not None:
            self.features.requires_grad_(False)
        self.branches = nn.ModuleList(AutoRegressor(config) for _ in range(NUM_COMMANDS))
        self.states = state_width(config)
        self.state_branches: nn.ModuleList | None = None
        self.state_config: WaypointConfig | None = None  # what each state branch is
        self.state_mean: Tensor
        self.state_std: Tensor
        if config.state_branch:  # each branch as a states-alone network's
            alone = replace(
                config, in_features=self.states, input=FeatureInput.EKF, karnet=None, state_branch=False
            )
            self.state_branches = nn.ModuleList(AutoRegressor(alone) for _ in range(NUM_COMMANDS))
            self.state_config = alone
            for branch in self.branches:
                assert isinstance(branch, AutoRegressor)
                branch.start_at_zero()
            # the state branch's own scaling, as the states-alone network scales them (robust_scaling's
            # floor depends on every column it sees: the latents' would change the states')
            self.register_buffer("state_mean", torch.zeros(self.states))
            self.register_buffer("state_std", torch.ones(self.states))
        self.feature_mean: Tensor
        self.feature_std: Tensor
        self.register_buffer("feature_mean", torch.zeros(config.in_features))
        self.register_buffer("feature_std", torch.ones(config.in_features))

    def head_parameters(self) -> list[nn.Parameter]:
        """What training moves: both sets of branches (the frozen KARNet stays as it is)."""
        alone = list(self.state_branches.parameters()) if self.state_branches is not None else []
        return [*self.branches.parameters(), *alone]

    def set_scaling(self, features: Tensor) -> None:
        """Z-score with the (N, F) train features' robust scaling (`features.robust_scaling`)."""
        mean, std = robust_scaling(features)
        self.feature_mean.copy_(mean)
        self.feature_std.copy_(std)
        if self.state_branches is not None:
            mean, std = robust_scaling(features[:, -self.states :])
            self.state_mean.copy_(mean)
            self.state_std.copy_(std)

    def train(self, mode: bool = True) -> WaypointNet:
        super().train(mode)
        if self.features is not None:
            self.features.eval()  # frozen: BatchNorm keeps the statistics it was trained with
        return self

    @property
    def frozen(self) -> FrozenFeatures:
        return FrozenFeatures(self.config.input, self.features)

    def extract(self, frames: Tensor, state_c: Tensor, state_p: Tensor) -> Tensor:
        """(B, T, 1, H, W) frames in [0, 1] and (B, T, S) normalised states -> (B, F) [l̂_{t+1}, l_t (, the window's states)]."""
        return self.frozen.extract(frames, state_c, state_p)

    def forward(self, features: Tensor, command: Tensor) -> tuple[Tensor, Tensor]:
        """(B, F) features, (B,) commands -> (B, n, 2) waypoints (m, car frame), (B,) speed (m/s)."""
        z = (features - self.feature_mean) / self.feature_std
        outputs = [branch(z) for branch in self.branches]
        if self.state_branches is not None:
            states = (features[:, -self.states :] - self.state_mean) / self.state_std
            alone = [branch(states) for branch in self.state_branches]
            outputs = [(w + w_s, v + v_s) for (w, v), (w_s, v_s) in zip(outputs, alone, strict=True)]
        waypoints = torch.stack([w for w, _ in outputs], dim=1)  # (B, 4, n, 2)
        speeds = torch.stack([s for _, s in outputs], dim=1)  # (B, 4)
        rows = torch.arange(len(features), device=features.device)
        index = command.long().clamp(0, NUM_COMMANDS - 1)
        return waypoints[rows, index], speeds[rows, index]

    def start_states_from(self, alone: WaypointNet) -> None:
        """The state branches from a trained states-alone network (the same windows, so the same scaling
        of the state features: checked)."""
        mine = self.state_config
        if self.state_branches is None or mine is None or alone.config.input is not FeatureInput.EKF:
            raise ValueError("start_states_from: a head with a state branch, from a states-alone network")
        differ = [f.name for f in fields(mine) if getattr(mine, f.name) != getattr(alone.config, f.name)]
        if differ:
            raise ValueError(f"the states-alone network differs from the branch in {', '.join(differ)}")
        if not (
            torch.allclose(self.state_mean, alone.feature_mean)
            and torch.allclose(self.state_std, alone.feature_std)
        ):
            raise ValueError("the states-alone network scales its states otherwise: another dataset or split")
        self.state_branches.load_state_dict(alone.branches.state_dict())


def waypoint_loss(
    predicted: tuple[Tensor, Tensor], waypoints: Tensor, speed: Tensor, speed_weight: float = 1.0
) -> Tensor:
    """L1 on the (B, n, 2) waypoints (m) plus `speed_weight` x L1 on the (B,) speed (m/s)."""
    return F.l1_loss(predicted[0], waypoints) + speed_weight * F.l1_loss(predicted[1], speed)


def window_losses(
    predicted: tuple[Tensor, Tensor], waypoints: Tensor, speed: Tensor, speed_weight: float = 1.0
) -> Tensor:
    """`waypoint_loss` per window, (B,): its mean over the windows is the batch's loss."""
    on_waypoints = (predicted[0] - waypoints).abs().mean(dim=(1, 2))
    return on_waypoints + speed_weight * (predicted[1] - speed).abs()
