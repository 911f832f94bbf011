"""What a training run is: its stage, its options, its model, the dataset it read, and the names of its files.

A run folder holds:

    RUN/config.json   stage, the whole RunConfig (its model under the stage's key, see run_folder),
                      dataset version and recipe ids, parent runs, and beside them the provenance
                      (karnet, torch and Python versions, device, command line, git commit; never
                      part of the run's identity, see training.provenance)
    RUN/metrics.csv   one row per training step and per evaluation
    RUN/last.pt       weights, optimiser, scheduler, position (epoch, step), RNG state, config
    RUN/best.pt       the same at the best validation score: the lowest loss (ae, karnet), the highest
                      balanced accuracy (classifier)
    RUN/features-<split>.pt  a head's frozen features (classifier, waypoints; karnet_models.features)
    RUN/loss.png, RUN/frames.png
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import TypeVar

from karnet_data.errors import ConfigError
from karnet_data.format.dataset import Dataset
from karnet_models.autoencoder import AutoencoderConfig
from karnet_models.classifier import ClassifierConfig
from karnet_models.driving.waypoints import WaypointConfig
from karnet_models.karnet import KARNetConfig
from karnet_models.losses import Loss
from karnet_models.windows import Normaliser, StateForm

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
LAST_CHECKPOINT = "last.pt"
BEST_CHECKPOINT = "best.pt"
LOSS_PICTURE = "loss.png"
FRAMES_PICTURE = "frames.png"
# epoch: the one being trained; balanced_accuracy and macro_f1: classifier evaluations
METRICS_COLUMNS = ("step", "epoch", "phase", "loss", "accuracy", "balanced_accuracy", "macro_f1", "lr")
CHECKPOINT_FORMAT = 1


class Stage(enum.StrEnum):
    """A training stage; karnet_models.training.registry says how each is resolved, built and trained."""

    AE = "ae"
    KARNET = "karnet"
    CLASSIFIER = "classifier"
    WAYPOINTS = "waypoints"


ModelConfig = AutoencoderConfig | KARNetConfig | ClassifierConfig | WaypointConfig
M = TypeVar("M", AutoencoderConfig, KARNetConfig, ClassifierConfig, WaypointConfig)
MODEL_CONFIGS: dict[Stage, type[ModelConfig]] = {
    Stage.AE: AutoencoderConfig,
    Stage.KARNET: KARNetConfig,
    Stage.CLASSIFIER: ClassifierConfig,
    Stage.WAYPOINTS: WaypointConfig,
}
# config.json's key for each stage's model: a run writes its model under its own key, null under the others
MODEL_KEYS = {Stage.AE: "autoencoder", Stage.KARNET: "karnet", Stage.CLASSIFIER: "classifier",
              Stage.WAYPOINTS: "waypoints"}  # fmt: skip


# The classifier's default weight decay: on the --standard features of results/standard (3 seeds, 4,656
# train windows) the head on [l̂, l_t, states] scored 0.67 balanced without it, 0.72 with 1e-2 (validation
# and test alike), the EKF state alone 0.72 -> 0.76, the images alone unchanged.
HEAD_WEIGHT_DECAY = 1e-2


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    epochs: int | None = 10  # training stops at `epochs` or `max_steps`, whichever comes first
    max_steps: int | None = None
    batch_size: int = 64
    lr: float = 1e-3
    lr_final: float = 1e-5  # cosine decay from lr to lr_final over the planned steps
    seed: int = 0
    window: int = 4  # frames per window (the autoencoder trains on single frames)
    loss: Loss = Loss.MSSSIM  # reconstruction loss of ae and karnet; the classifier uses cross-entropy
    checkpoint_every: int = 500  # steps between last.pt saves (and at every epoch end)
    eval_every: int | None = None  # steps between validations; None: at the end of every epoch
    bucket_row_groups: int = 8  # row groups shuffled together (see WindowBatches)
    # KARNet: the last `horizon` frames of each window are predicted open loop (the network's own
    # predictions fed back); 1 = every frame predicted from the true one before it (the paper)
    horizon: int = 1
    freeze_autoencoder: bool = False  # KARNet: train the GRU alone on the pre-trained autoencoder
    reconstruction_weight: float = 0.0  # KARNet: weight of the frames' own reconstruction in the loss
    # KARNet on a frozen autoencoder: the loss between the predicted latents and the encoder's latents of
    # the true frames, not between decoded and true pixels (the decoder is fixed, so the true latent
    # decodes to the ceiling's frame; no decoder pass or backward: 2.5-3x cheaper a step on a CPU)
    latent_loss: bool = False
    # KARNet with latent_loss: each predicted frame's MSE divided by that of copying the last latent the
    # network read (the batch's, detached), so that every horizon weighs alike: plain MSE grows with the
    # horizon and lets the far frames' errors drown the one-frame prediction (issue 21's 1-frame bar)
    relative_loss: bool = False
    # Adam's L2 penalty; the classifier's default is HEAD_WEIGHT_DECAY (a head on a few thousand windows
    # of hundreds of features memorises the latents without it)
    weight_decay: float = 0.0

    def __post_init__(self) -> None:
        if self.epochs is None and self.max_steps is None:
            raise ConfigError("give --epochs or --max-steps (or both)")
        for name in (
            "epochs",
            "max_steps",
            "batch_size",
            "window",
            "checkpoint_every",
            "eval_every",
            "horizon",
        ):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be at least 1, got {value}")
        if self.horizon >= self.window and self.horizon > 1:
            raise ConfigError(
                f"--horizon {self.horizon} leaves no context frame in a --window of {self.window}; "
                f"pass --window {self.horizon + 4} (4 frames of context) or more"
            )
        if self.latent_loss and not self.freeze_autoencoder:
            raise ConfigError("--latent-loss scores latents of a fixed encoder: add --freeze-autoencoder")
        if self.relative_loss and not self.latent_loss:
            raise ConfigError(
                "--relative-loss divides the latents' MSE by the latent copy's: add --latent-loss"
            )
        if not self.weight_decay >= 0:
            raise ConfigError(f"--weight-decay must be >= 0, got {self.weight_decay}")
        if not self.reconstruction_weight >= 0:
            raise ConfigError(f"--reconstruction-weight must be >= 0, got {self.reconstruction_weight}")
        if not self.lr > 0 or self.lr_final < 0:
            raise ConfigError(
                f"--lr must be positive and lr_final non-negative, got {self.lr}, {self.lr_final}"
            )


@dataclass(frozen=True, kw_only=True)
class DataRef:
    path: str
    version_id: str
    recipe_id: str
    normaliser: Normaliser  # the train-split statistics the EKF states were normalised with

    @staticmethod
    def of(
        dataset: Dataset, normaliser: Normaliser | None = None, state: StateForm = StateForm.PAPER
    ) -> DataRef:
        """The dataset as a run records it; `normaliser` defaults to its train statistics of `state`."""
        return DataRef(
            path=dataset.location,  # the absolute folder, or the URL
            version_id=dataset.version_id,
            recipe_id=dataset.recipe_id,
            normaliser=normaliser or Normaliser.from_dataset(dataset, state),
        )


@dataclass(frozen=True, kw_only=True)
class InitRef:
    """The run a fine-tuned run started from (`--init`, training.finetune): its folder and the version id
    of the dataset it was trained on."""

    run: str
    version_id: str


@dataclass(frozen=True, kw_only=True)
class RunConfig:
    stage: Stage
    train: TrainConfig
    data: DataRef
    model: ModelConfig  # of the stage's type (MODEL_CONFIGS)
    parents: dict[str, str] = field(default_factory=dict)  # stage -> run folder it started from
    init: InitRef | None = None  # --init: the run of the same stage whose weights it started from

    def __post_init__(self) -> None:
        kind = MODEL_CONFIGS[self.stage]
        if not isinstance(self.model, kind):
            raise ConfigError(f"a {self.stage} run holds a {kind.__name__}, got {type(self.model).__name__}")
        if self.init is not None and self.parents.get("init") != self.init.run:
            # the lineage names every run it started from: the init run beside --ae / --karnet
            object.__setattr__(self, "parents", {**self.parents, "init": self.init.run})

    def model_of(self, kind: type[M]) -> M:
        """The model config, as the type the caller's stage holds (a TypeError for another: a bug)."""
        if not isinstance(self.model, kind):
            raise TypeError(f"a {self.stage} run holds a {type(self.model).__name__}, not a {kind.__name__}")
        return self.model
