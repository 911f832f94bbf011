"""A driving policy from the world model: frames and EKF states -> KARNet -> waypoints -> PID -> controls.

Each control period: the observation's window of frames (oldest first, resized to the autoencoder's
side as at training) and each frame's state in the form the KARNet trained on (`paper`: the EKF's
[p, v]; `ego`: the vehicle-frame state), both made online by `karnet_data.stages.observe`, the code that
made the dataset's columns, normalised with the
statistics it trained on (a state before the filter started, NaN, enters as the mean, 0), give
`[l̂_{t+1}, l_t]` (and the window's states after them where the KARNet fuses them); the command picks
the branch; the PID steers towards waypoint `waypoint_index` (the authors took the second, 1.0 s ahead)
at the predicted speed ahead. It matches `karnet_models.experiment.closed_loop.policies.Policy` by structure
(karnet_models.driving never imports the simulator).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt
import torch

from karnet_models.driving.pid import PidConfig, PidController
from karnet_models.driving.waypoints import WaypointNet
from karnet_models.errors import RunError
from karnet_models.features import FeatureInput
from karnet_models.windows import Normaliser, StateForm, resize_frames


class Observation(Protocol):
    """What the policy reads (closed_loop.Observation has these)."""

    @property
    def frames(self) -> Sequence[npt.NDArray[np.uint8]]: ...  # (H, W) each, oldest first

    @property
    def corrected(self) -> npt.NDArray[np.float64]: ...  # (T, 4) [east, north, v_east, v_north]

    @property
    def predicted(self) -> npt.NDArray[np.float64]: ...

    @property
    def ego_corrected(self) -> npt.NDArray[np.float64]: ...  # (T, 4) the same state in the car's frame

    @property
    def ego_predicted(self) -> npt.NDArray[np.float64]: ...

    @property
    def speed_mps(self) -> float: ...

    @property
    def command(self) -> int: ...

    @property
    def dt_s(self) -> float: ...


@dataclass(frozen=True)
class Control:
    steering_rad: float  # positive left
    accel_mps2: float


def states_of(obs: Observation, form: StateForm) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """The (T, 4) corrected and predicted states of the window in `form`, unnormalised: each frame's own,
    as the dataset's columns hold them (stages.observe made both)."""
    if form is StateForm.EGO:
        return obs.ego_corrected, obs.ego_predicted
    return obs.corrected, obs.predicted


class WaypointPolicy:
    """The frozen KARNet and the waypoint branches, then the authors' PID."""

    autopilot = False

    def __init__(
        self,
        net: WaypointNet,
        normaliser: Normaliser,
        *,
        name: str = "model",
        pid: PidConfig | None = None,
        waypoint_index: int = 1,
    ) -> None:
        reads_frames = net.config.input is not FeatureInput.EKF
        if net.config.karnet is None and reads_frames:
            raise RunError("a driving policy needs a waypoint network with its frozen KARNet")
        self.net = net.eval()
        self.normaliser = normaliser
        self.name = name
        self.pid_config = pid or PidConfig()
        self.waypoint_index = waypoint_index
        # the side frames are read at; None for the states-alone baseline, which reads none
        self.side = net.config.karnet.autoencoder.image_size if net.config.karnet is not None else None
        self.pid: PidController | None = None
        self.last_waypoints = np.zeros((net.config.n_waypoints, 2))  # (n, 2) m, the car's frame
        self.last_speed_mps = 0.0

    def reset(self) -> None:
        self.pid = None
        self.last_waypoints = np.zeros_like(self.last_waypoints)
        self.last_speed_mps = 0.0

    @torch.no_grad()
    def features(self, obs: Observation) -> torch.Tensor:
        """(1, in_features) the frozen KARNet's features of the window: what the branches read."""
        device = self.net.feature_mean.device
        window = len(obs.frames)
        if self.side is None:  # the states alone: no frame is resized or read
            images = torch.zeros(1, window, 1, 1, 1, device=device)
        else:
            frames = resize_frames(np.stack(list(obs.frames)), self.side)  # (T, S, S)
            images = torch.from_numpy(frames).to(device).float().div_(255.0)[None, :, None]  # (1, T, 1, S, S)
        normalised = self.normaliser.apply(np.hstack(states_of(obs, self.normaliser.state)))  # (T, 8)
        states = torch.from_numpy(np.nan_to_num(normalised, nan=0.0)).to(device)[None]  # (1, T, 8)
        half = states.shape[-1] // 2
        features = self.net.extract(images, states[..., :half], states[..., half:])  # (1, 2L [+ T 2S])
        if features.shape[1] != self.net.config.in_features:  # a fused head reads T x the state
            raise RunError(
                f"{self.name}: its head reads {self.net.config.in_features} features, but its KARNet on "
                f"the closed loop's {window} frames gives {features.shape[1]}; train the waypoints "
                f"again with --window {window} (a run from before features format 3 read only the "
                "last state)"
            )
        return features

    @torch.no_grad()
    def plan(self, obs: Observation) -> tuple[npt.NDArray[np.float64], float]:
        """(n, 2) waypoints in the car's frame (m) and the target speed (m/s)."""
        features = self.features(obs)
        waypoints, speed = self.net(features, torch.tensor([obs.command], device=features.device))
        return waypoints[0].cpu().numpy().astype(np.float64), float(speed[0])

    def act(self, obs: Observation) -> Control:
        if self.pid is None:
            self.pid = PidController(obs.dt_s, self.pid_config)
        self.last_waypoints, self.last_speed_mps = self.plan(obs)
        target = self.last_waypoints[min(self.waypoint_index, len(self.last_waypoints) - 1)]
        steering, accel = self.pid.step(
            (float(target[0]), float(target[1])), self.last_speed_mps, obs.speed_mps
        )
        return Control(steering, accel)
