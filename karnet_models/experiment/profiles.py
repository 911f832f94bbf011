"""What `karnet reproduce` trains: the experiment's settings, and its three profiles.

- `PAPER` (the default, for a GPU): the paper's autoencoder (256 px, widths 2..64, a 128-vector latent,
  MS-SSIM), 10 epochs per stage, 5 seeds.
- `STANDARD` (<= 90 min on a 2-core CPU, 3 seeds) and `QUICK` (<= 15 min, 1 seed): 64 px frames, a wider
  encoder (16, 32, 64, 64) with a spatial 8x4x4 latent and MSE, the sizes issue 11 measured to learn on
  a CPU; KARNet and the classifiers as in the paper otherwise.

Every profile trains the classifier head as the paper does (MLP 128-128-64-9, Adam 1e-3, batches of 64)
for 3,000 steps on frozen features (with weight decay 1e-2: `HEAD_WEIGHT_DECAY`), validating every 100 and keeping the best validation balanced
accuracy, with class-balanced cross-entropy. The fusion comparison runs with both state forms; `ego`
comes first and is the one `fusion.<mode>` reports, because it is the form that carries the signal
(the paper's world-frame [p, v] does not generalise across drives that start at different places).

`TRANSFER_PROFILES` size `karnet reproduce --data` (the sim-to-real table) from the same models.
`DRIVE_PROFILES` size `karnet reproduce --drive` (the closed-loop table): the same autoencoder and KARNet
training as the profile of the same name, then the waypoint network (head only, on frozen features) and
`episodes` closed-loop episodes per model.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Literal

from karnet_data.errors import ConfigError
from karnet_models.autoencoder import AutoencoderConfig, Latent
from karnet_models.karnet import Fusion
from karnet_models.losses import Loss
from karnet_models.metrics import ClassWeights
from karnet_models.training.config import HEAD_WEIGHT_DECAY, TrainConfig
from karnet_models.windows import StateForm
from karnet_models.world_model import HORIZONS

# torch threads of `karnet reproduce`: these models are small, and on a 2-core machine shared with anything
# else two threads wait at every op for the one that was descheduled (an AE step: 2.5 s with 2, 0.15 s with 1).
THREADS = 1
CLASSIFIER = TrainConfig(
    epochs=None, max_steps=3000, batch_size=64, lr=1e-3, eval_every=100, weight_decay=HEAD_WEIGHT_DECAY
)
CPU_AUTOENCODER = AutoencoderConfig(widths=(16, 32, 64, 64), latent=Latent.SPATIAL)
# The waypoint heads of the offline comparison (issue 21's "no worse than its parts"): the drive table's
# budget, with the classifier's weight decay; a fused head's state branch starts as the states-alone run
WAYPOINTS = TrainConfig(
    epochs=None, max_steps=600, batch_size=64, lr=1e-3, eval_every=100, weight_decay=HEAD_WEIGHT_DECAY
)


@dataclass(frozen=True, kw_only=True)
class ExperimentConfig:
    seeds: int = 5
    autoencoder: AutoencoderConfig = field(default_factory=AutoencoderConfig)
    ae: TrainConfig = TrainConfig(epochs=10, batch_size=64)
    karnet: TrainConfig = TrainConfig(epochs=10, batch_size=16)
    classifier: TrainConfig = CLASSIFIER
    states: tuple[StateForm, ...] = (StateForm.EGO, StateForm.PAPER)  # the first is `fusion.<mode>`
    class_weights: ClassWeights = ClassWeights.BALANCED
    eval_batch_size: int = 32
    quality_windows: int | None = None  # test windows scored for MS-SSIM (None: all of them)
    bootstrap: int = 2000  # resamples of the paired differences
    bootstrap_block: int = 20  # consecutive test windows resampled together (1 s at 20 fps)
    # the classes predicted: the action this many seconds after each window (0 first: the paper's task)
    label_ahead_s: tuple[float, ...] = (0.0,)
    horizons: tuple[int, ...] = HORIZONS  # frames ahead the world model is scored at (open loop)
    world_model_windows: int | None = None  # test windows scored at the horizons (None: all)
    compare_absolute: bool = False  # also the paper's absolute prediction (images only), for the report
    # the waypoint network on every KARNet and on the states alone, scored by test L1 (None: not trained)
    waypoints: TrainConfig | None = WAYPOINTS


PAPER = ExperimentConfig()

# KARNet in the CPU profiles: the GRU alone on the frozen autoencoder (the pictures stay the pretrained
# ones, and the AE's reconstruction is the ceiling of every prediction), the last 10 frames (0.5 s at
# 20 fps) of each 12-frame window rolled out from its own predictions, where copying the last frame
# falls off. The loss on latents, not MS-SSIM on decoded frames: the decoder is fixed, so the true
# frame's latent decodes to the ceiling's frame, and a step without the decoder's pass and backward is
# what lets these profiles train at 10 frames in their time (see TrainConfig.latent_loss); the report
# scores MS-SSIM. 1,000 steps (under 2 epochs of --standard's 4,656 train windows): measured on its
# seed-0 early-ego KARNet (400 test windows), 10 frames ahead 0.896 after 500 steps, 0.911 after 1,000,
# 0.920 after 2,000 (copy-last 0.854), one frame ahead 0.952 / 0.953 / 0.955 (the AE's ceiling 0.962).
OPEN_LOOP = TrainConfig(
    epochs=None,
    max_steps=1000,
    batch_size=8,
    lr=2e-3,
    loss=Loss.MSE,
    eval_every=500,  # a validation pass encodes every window of the split: twice a run, not ten times
    window=12,
    horizon=10,
    freeze_autoencoder=True,
    latent_loss=True,
)

QUICK = ExperimentConfig(
    seeds=1,
    autoencoder=CPU_AUTOENCODER,
    ae=TrainConfig(epochs=None, max_steps=2000, batch_size=32, lr=2e-3, loss=Loss.MSE, eval_every=250),
    karnet=dataclasses.replace(OPEN_LOOP, max_steps=200, eval_every=100),
    classifier=CLASSIFIER,
    quality_windows=300,
    world_model_windows=200,
    compare_absolute=True,
)

STANDARD = ExperimentConfig(
    seeds=3,
    autoencoder=CPU_AUTOENCODER,
    ae=TrainConfig(epochs=None, max_steps=4000, batch_size=32, lr=2e-3, loss=Loss.MSE, eval_every=250),
    karnet=OPEN_LOOP,
    classifier=CLASSIFIER,
    quality_windows=None,
    world_model_windows=400,
    compare_absolute=True,
    label_ahead_s=(0.0, 0.5),  # the action at the frame (the paper's task) and half a second later
)

PROFILES = {"quick": QUICK, "standard": STANDARD, "paper": PAPER}


@dataclass(frozen=True, kw_only=True)
class DaggerConfig:
    """`karnet dagger` and the DAgger rows of `reproduce --drive` (experiment.dagger)."""

    rounds: int = 3  # DAgger rounds after behaviour cloning (round 0)
    episodes: int = 6  # drives recorded per round
    expert_share: float = 0.5  # beta of round 1: the chance that the expert drives a decision
    decay: float = 0.5  # beta_r = expert_share * decay ** (r - 1)
    seed: int = 0  # of the rounds' drives
    eval_episodes: int = 10
    eval_seed: int = 0
    # the rounds between cloning and the last scored on the first this many evaluation episodes (None:
    # all): the curve over rounds for less driving; cloning and the last round always drive all of them
    round_eval_episodes: int | None = None
    waypoints: TrainConfig = TrainConfig(epochs=None, max_steps=600, batch_size=64, lr=1e-3, eval_every=100)
    workers: int = 1  # processes for each round's drives and dataset build (the same results for any count)

    def __post_init__(self) -> None:
        if self.rounds < 0 or self.episodes < 1 or self.eval_episodes < 1:
            raise ConfigError("rounds must be >= 0, episodes and eval_episodes >= 1")
        if self.round_eval_episodes is not None and not 1 <= self.round_eval_episodes <= self.eval_episodes:
            raise ConfigError(
                f"round_eval_episodes must be in 1..eval_episodes ({self.eval_episodes}), "
                f"got {self.round_eval_episodes}"
            )
        if not (0.0 <= self.expert_share <= 1.0 and 0.0 <= self.decay <= 1.0):
            raise ConfigError(
                f"expert_share and decay must be in 0..1, got {self.expert_share}, {self.decay}"
            )

    def share(self, round_: int) -> float:
        return self.expert_share * self.decay ** (round_ - 1)

    def scored_episodes(self, round_: int) -> int:
        """How many of the evaluation episodes round `round_` is scored on."""
        if round_ in (0, self.rounds) or self.round_eval_episodes is None:
            return self.eval_episodes
        return self.round_eval_episodes


Algo = Literal["ddpg", "td3"]
ResidualOn = Literal["all", "speed"]  # experiment.closed_loop.rl_env.CORRECTED


@dataclass(frozen=True, kw_only=True)
class RlConfig:
    """`karnet train rl` and the RL rows of `reproduce --rl` (experiment.rl)."""

    algo: Algo = "td3"
    steps: int = 20_000  # environment steps of RL (after the imitation steps)
    seed: int = 0
    imitation_steps: int = 400  # steps the waypoint network drives to teach the actor
    imitation_epochs: int = 30  # passes of the actor's regression (batches of batch_size) over them
    critic_warmup: int = 1_000  # RL steps before the actor moves
    batch_size: int = 64
    buffer_size: int = 100_000
    learning_rate: float = 1e-4
    noise_sigma: float = 0.1  # Gaussian exploration noise on the [-1, 1] action
    hidden: tuple[int, ...] = (256, 256)
    checkpoint_every: int = 1_000
    eval_episodes: int = 10
    eval_seed: int = 0
    # training environments side by side (SB3's SubprocVecEnv, a process each, when > 1): each learning
    # step takes a step of every one and one update, so more envs also means fewer updates per transition
    envs: int = 1
    # > 0: the agent's action is a correction of the imitation policy's, at most this much in the [-1, 1]
    # action units per component (experiment.closed_loop.rl_env.ResidualAction); 0: the whole action
    residual: float = 0.0
    residual_on: ResidualOn = "all"  # what a residual agent corrects: the whole action, or the speed alone
    reward_scale: float = 1.0  # the critic learns from reward x this (experiment.replay says why)
    n_steps: int = 1  # the critic's targets: n-step returns (SB3's NStepReplayBuffer) when > 1

    def __post_init__(self) -> None:
        if self.envs < 1:
            raise ConfigError(f"--envs must be >= 1, got {self.envs}")
        if not (self.reward_scale > 0.0 and math.isfinite(self.reward_scale)) or self.n_steps < 1:
            raise ConfigError(
                f"--reward-scale must be > 0 and --n-steps >= 1, got {self.reward_scale}, {self.n_steps}"
            )
        if self.residual_on not in ("all", "speed"):
            raise ConfigError(f"--residual-on must be all or speed, got {self.residual_on!r}")
        if self.residual == 0.0 and self.residual_on != "all":
            raise ConfigError("--residual-on needs a --residual above 0 (the agent's correction's bound)")
        if not 0.0 <= self.residual <= 2.0:
            raise ConfigError(
                f"--residual must be in [0, 2] (the [-1, 1] action's units), got {self.residual}"
            )
        if self.algo not in ("ddpg", "td3"):
            raise ConfigError(f"--algo must be ddpg or td3, got {self.algo!r}")
        if (
            min(self.steps, self.imitation_steps, self.imitation_epochs, self.eval_episodes, self.batch_size)
            < 1
        ):
            raise ConfigError(
                "steps, imitation_steps, imitation_epochs, eval_episodes and batch_size must be >= 1"
            )


@dataclass(frozen=True, kw_only=True)
class DriveExperimentConfig:
    """`karnet reproduce --drive`: per seed the autoencoder, KARNet per fusion mode and state form, the
    waypoint network on each, then `episodes` closed-loop episodes of each (the same ones for every model)."""

    seeds: int = 5
    autoencoder: AutoencoderConfig = field(default_factory=AutoencoderConfig)
    ae: TrainConfig = TrainConfig(epochs=10, batch_size=64)
    karnet: TrainConfig = TrainConfig(epochs=10, batch_size=16)
    waypoints: TrainConfig = TrainConfig(epochs=None, max_steps=3000, batch_size=64, lr=1e-3, eval_every=250)
    states: tuple[StateForm, ...] = (StateForm.EGO, StateForm.PAPER)
    episodes: int = 10
    episode_seed: int = 0  # the episodes' traffic and sensor noise: `karnet eval-drive --seed`
    # DAgger after behaviour cloning (experiment.dagger) for the cells named here (drive_table.cell_name:
    # none, late-ego, ...); its evaluation is the table's episodes, its training the `waypoints` budget
    dagger: DaggerConfig = DaggerConfig()
    dagger_cells: tuple[str, ...] = ("none", "late-ego", "early-ego", "late-paper", "early-paper")
    # `reproduce --rl`: RL (experiment.rl) from each named cell's behaviour-cloned waypoint network
    rl: RlConfig | None = None
    rl_cells: tuple[str, ...] = ("none", "late-ego", "early-ego", "late-paper", "early-paper")

    def __post_init__(self) -> None:
        fewer = self.dagger.round_eval_episodes
        if fewer is not None and fewer > self.episodes:  # DAgger is scored on the table's episodes
            raise ConfigError(
                f"dagger.round_eval_episodes must be <= episodes ({self.episodes}), got {fewer}"
            )


DRIVE_PAPER = DriveExperimentConfig()
DRIVE_QUICK = DriveExperimentConfig(  # <= 15 min on a 2-core CPU: half QUICK's autoencoder steps
    seeds=1,
    autoencoder=CPU_AUTOENCODER,
    ae=TrainConfig(epochs=None, max_steps=1000, batch_size=32, lr=2e-3, loss=Loss.MSE, eval_every=250),
    karnet=QUICK.karnet,
    waypoints=TrainConfig(epochs=None, max_steps=600, batch_size=64, lr=1e-3, eval_every=100),
    episodes=5,
    dagger=DaggerConfig(rounds=2, episodes=6, eval_episodes=5),  # scored on the table's episodes
    dagger_cells=("none",),  # the images-only model: what --quick shows DAgger on
)
# <= 90 min on a 2-core CPU, where the closed loop's speed bounds it: --quick's models (four
# DAgger rounds took those seed-0 KARNets from 0.08-0.42 to 0.50-0.79, 5 episodes), DAgger on the ego cells
# and images only, the rounds between cloning and the last scored on 3 of the 20 episodes (the curve).
DRIVE_STANDARD = DriveExperimentConfig(
    seeds=3,
    autoencoder=CPU_AUTOENCODER,
    ae=DRIVE_QUICK.ae,
    karnet=DRIVE_QUICK.karnet,
    waypoints=DRIVE_QUICK.waypoints,
    episodes=20,  # per policy: enough for a 95 % interval on route completion
    dagger=DaggerConfig(rounds=4, episodes=6, eval_episodes=20, round_eval_episodes=3),
    dagger_cells=("none", "late-ego", "early-ego"),
    rl_cells=("none", "late-ego", "early-ego"),  # --rl's 90 minutes hold these three
)
# `reproduce --rl`: the form that RESULTS's probes (issue 23, runs A-K) found to gain over imitation: a
# residual on the target speed alone (whole actions and steering corrections left the road sooner), the
# critic on scaled 5-step returns, two envs side by side; run G's flags at the standard budget
RL_STANDARD = RlConfig(
    steps=5_000, imitation_steps=400, critic_warmup=2_000, residual=0.3, residual_on="speed",
    reward_scale=0.01, n_steps=5, noise_sigma=0.3, envs=2,
)  # fmt: skip
RL_QUICK = dataclasses.replace(
    RL_STANDARD, steps=1_000, imitation_steps=200, critic_warmup=300, checkpoint_every=500
)
RL_PROFILES = {"quick": RL_QUICK, "standard": RL_STANDARD, "paper": RlConfig()}
DRIVE_PROFILES = {"quick": DRIVE_QUICK, "standard": DRIVE_STANDARD, "paper": DRIVE_PAPER}


@dataclass(frozen=True, kw_only=True)
class TransferConfig:
    """`karnet reproduce --data` (experiment.transfer): the sim models once, then per seed the runs on the
    real data; spans of time in seconds, made frames at each dataset's camera rate."""

    seeds: int = 3
    autoencoder: AutoencoderConfig = CPU_AUTOENCODER
    pretrain_ae: TrainConfig = STANDARD.ae  # on the sim data
    pretrain_karnet: TrainConfig = STANDARD.karnet
    ae: TrainConfig = STANDARD.ae  # on the real data, from scratch and fine-tuned alike
    karnet: TrainConfig = STANDARD.karnet
    classifier: TrainConfig = CLASSIFIER
    fusion: Fusion = Fusion.EARLY  # how `images_state` fuses the EKF state (the paper's form)
    state: StateForm = StateForm.EGO
    class_weights: ClassWeights = ClassWeights.BALANCED
    window_s: float = 0.6  # KARNet's window: 12 frames at 20 Hz, 6 at 10 Hz
    horizon_s: float = 0.5  # the last frames of it predicted open loop
    classifier_window_s: float = 0.2  # frames the classifier's features come from
    bootstrap: int = 2000
    bootstrap_block_s: float = 1.0  # consecutive test windows resampled together
    eval_batch_size: int = 32

    def __post_init__(self) -> None:
        if self.fusion is Fusion.NONE:
            raise ConfigError("TransferConfig.fusion is how images_state fuses the state: late or early")
        if self.seeds < 1 or not (self.window_s > self.horizon_s > 0 and self.classifier_window_s > 0):
            raise ConfigError("seeds >= 1 and window_s > horizon_s > 0, classifier_window_s > 0")
        if not self.pretrain_karnet.freeze_autoencoder:  # the real data's autoencoder starts from the sim's
            raise ConfigError(
                "TransferConfig.pretrain_karnet must freeze the autoencoder: the fine-tuned GRU runs on the"
                " sim autoencoder fine-tuned on the real data, which must be the one it learned on"
            )


# `reproduce --data`: QUICK's models, within 15 min on a 2-core CPU with two seeds (so that every cell has a
# spread). The autoencoder dominates (about 8 steps/s): half QUICK's steps on the sim, 400 on the real data
# for either init (the same budget, so what pretraining buys is what it saves), the classifier heads
# half QUICK's steps.
TRANSFER_QUICK = TransferConfig(
    seeds=2,
    pretrain_ae=dataclasses.replace(QUICK.ae, max_steps=1000),
    pretrain_karnet=QUICK.karnet,
    ae=dataclasses.replace(QUICK.ae, max_steps=400, eval_every=100),
    karnet=QUICK.karnet,
    classifier=dataclasses.replace(CLASSIFIER, max_steps=1500),
)
TRANSFER_STANDARD = TransferConfig(
    seeds=3,
    pretrain_ae=STANDARD.ae,
    pretrain_karnet=STANDARD.karnet,
    ae=dataclasses.replace(STANDARD.ae, max_steps=2000),
    karnet=STANDARD.karnet,
)
TRANSFER_PAPER = TransferConfig(
    seeds=5,
    autoencoder=PAPER.autoencoder,
    pretrain_ae=PAPER.ae,
    pretrain_karnet=dataclasses.replace(PAPER.karnet, freeze_autoencoder=True),
    ae=PAPER.ae,
    karnet=PAPER.karnet,
)
TRANSFER_PROFILES = {"quick": TRANSFER_QUICK, "standard": TRANSFER_STANDARD, "paper": TRANSFER_PAPER}
