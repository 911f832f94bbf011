"""KARNet: the autoencoder plus a GRU that predicts the next latent, fused with the EKF state.

    l_t      = W_fc1 [e_t, s...]        e_t = E(x_t), the frame's latent
    h_t      = GRU(l_t, h_{t-1})
    l̂_{t+1} = W_fc2 [h_t, s...]        x̂_{t+1} = D(l̂_{t+1})        (predict = absolute: the paper)
    l̂_{t+1} = e_t + W_fc2 [h_t, s...]                                (predict = change, W_fc2 = 0 at start)

Predicting the change starts at "nothing changes" (the latent copied, as good as copying the last
frame one step ahead) and learns what moves; predicting the whole latent from scratch never reached that
copy in 3,000 steps on a CPU-sized latent (issue 21).

Open loop (`rollout`): after `context` frames the network feeds its own prediction back as the next
frame's latent e_t, conditioned on the EKF states of the frames it predicts (the car's own motion,
known to the planner that asks), and so predicts frames `horizon` steps ahead.

Fusion says where the EKF states enter: `none` (images only), `early` (s^c_t and s^p_t beside e_t,
before the GRU) or `late` (s^c_t before the GRU, s^p_t beside h_t before the FC that feeds the decoder).
`state` says which EKF state that is (`paper`: world-frame [p, v]; `ego`: vehicle-frame, see windows).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from karnet_models.autoencoder import Autoencoder, AutoencoderConfig
from karnet_models.windows import StateForm


class Fusion(enum.StrEnum):
    NONE = "none"
    EARLY = "early"
    LATE = "late"


class Predict(enum.StrEnum):
    CHANGE = "change"  # l̂_{t+1} = e_t + delta, delta's layer starting at zero
    ABSOLUTE = "absolute"  # the paper's l̂_{t+1} = W_fc2 h_t


@dataclass(frozen=True, kw_only=True)
class KARNetConfig:
    autoencoder: AutoencoderConfig = field(default_factory=AutoencoderConfig)
    hidden_dim: int = 128  # GRU
    state_dim: int = 4  # paper: [east m, north m, v_east m/s, v_north m/s]; ego: EGO_FIELDS; normalised
    fusion: Fusion = Fusion.EARLY
    state: StateForm = StateForm.PAPER
    predict: Predict = Predict.CHANGE  # a recorded config without it is the paper's (run_folder reads it so)


class KARNet(nn.Module):
    def __init__(self, config: KARNetConfig) -> None:
        super().__init__()
        self.config = config
        latent, hidden, state = config.autoencoder.latent_dim, config.hidden_dim, config.state_dim
        before = {Fusion.NONE: 0, Fusion.EARLY: 2 * state, Fusion.LATE: state}[config.fusion]
        after = state if config.fusion is Fusion.LATE else 0
        self.autoencoder = Autoencoder(config.autoencoder)
        self.fc_in = nn.Linear(latent + before, latent)  # W_fc1
        self.gru = nn.GRUCell(latent, hidden)
        self.fc_out = nn.Linear(hidden + after, latent)  # W_fc2
        if config.predict is Predict.CHANGE:
            nn.init.zeros_(self.fc_out.weight)  # the first prediction: the latent copied
            nn.init.zeros_(self.fc_out.bias)
        self.frozen_autoencoder = False  # set by a stage that trains the GRU alone

    def train(self, mode: bool = True) -> KARNet:
        """As nn.Module.train, but a frozen autoencoder stays in eval mode (its BatchNorm statistics fixed)."""
        super().train(mode)
        if self.frozen_autoencoder:
            self.autoencoder.eval()
        return self

    def encode(self, frames: Tensor) -> Tensor:
        """(B, T, 1, H, W) -> (B, T, L): every frame through the encoder at once."""
        b, t = frames.shape[:2]
        return self.autoencoder.encode(frames.flatten(0, 1)).view(b, t, -1)

    def step(self, latent: Tensor, state_c: Tensor, state_p: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
        """One step: (B, L) latent of frame t, its (B, S) states and the GRU state -> (l̂_{t+1}, h_t)."""
        fusion = self.config.fusion
        before = {Fusion.NONE: [], Fusion.EARLY: [state_c, state_p], Fusion.LATE: [state_c]}[fusion]
        h = self.gru(self.fc_in(torch.cat([latent, *before], dim=-1)), h)
        after = [state_p] if fusion is Fusion.LATE else []
        out = self.fc_out(torch.cat([h, *after], dim=-1))  # (B, L)
        return (latent + out if self.config.predict is Predict.CHANGE else out), h

    def predict_latents(self, latents: Tensor, state_c: Tensor, state_p: Tensor) -> Tensor:
        """(B, T, L) latents, (B, T, S) states -> (B, T, L): step t predicts the latent of t+1."""
        return self.rollout(latents, state_c, state_p, context=latents.shape[1])

    def rollout(self, latents: Tensor, state_c: Tensor, state_p: Tensor, *, context: int) -> Tensor:
        """(B, T, L) latents and states of T frames -> (B, T, L) predicted latents of frames 2..T+1: the
        first `context` steps read the frames' own latents, the later ones the previous prediction
        (open loop; their states are those of the frames they stand for)."""
        h = latents.new_zeros(latents.shape[0], self.gru.hidden_size)  # (B, H)
        predicted: list[Tensor] = []
        for t in range(latents.shape[1]):
            latent = latents[:, t] if t < context else predicted[-1]
            out, h = self.step(latent, state_c[:, t], state_p[:, t], h)
            predicted.append(out)  # (B, L)
        return torch.stack(predicted, dim=1)

    def forward(self, frames: Tensor, state_c: Tensor, state_p: Tensor) -> tuple[Tensor, Tensor]:
        """Latents of the frames and the predicted next latents, both (B, T, L)."""
        latents = self.encode(frames)
        return latents, self.predict_latents(latents, state_c, state_p)

    def predict_frames(self, frames: Tensor, state_c: Tensor, state_p: Tensor) -> Tensor:
        """Frames 2..T predicted from frames 1..T-1: (B, T, 1, H, W) -> (B, T-1, 1, H, W)."""
        _, predicted = self(frames[:, :-1], state_c[:, :-1], state_p[:, :-1])
        b, t = predicted.shape[:2]
        return self.autoencoder.decode(predicted.flatten(0, 1)).view(b, t, *frames.shape[2:])
