"""What a training run is: its stage, its options, the dataset it read, and the names of its files.

A run folder holds:

    RUN/config.json   stage, the whole RunConfig, dataset version and recipe ids, parent runs
    RUN/metrics.csv   one row per training step and per evaluation
    RUN/last.pt       weights, optimiser, scheduler, position (epoch, step), RNG state, config
    RUN/best.pt       the same at the best validation score: the lowest loss (ae, karnet), the highest
                      balanced accuracy (classifier)
    RUN/features-<split>.pt  the classifier's frozen features (karnet_models.features)
    RUN/loss.png, RUN/frames.png
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from karnet_data.errors import ConfigError
from karnet_models.autoencoder import AutoencoderConfig
from karnet_models.classifier import ClassifierConfig
from karnet_models.driving.waypoints import WaypointConfig
from karnet_models.karnet import KARNetConfig
from karnet_models.losses import Loss
from karnet_models.windows import Normaliser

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
    AE = "ae"
    KARNET = "karnet"
    CLASSIFIER = "classifier"
    WAYPOINTS = "waypoints"  # karnet_models.training.waypoints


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

    def __post_init__(self) -> None:
        if self.epochs is None and self.max_steps is None:
            raise ConfigError("give --epochs or --max-steps (or both)")
        for name in ("epochs", "max_steps", "batch_size", "window", "checkpoint_every", "eval_every"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be at least 1, got {value}")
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


@dataclass(frozen=True, kw_only=True)
class RunConfig:
    stage: Stage
    train: TrainConfig
    data: DataRef
    autoencoder: AutoencoderConfig | None = None
    karnet: KARNetConfig | None = None
    classifier: ClassifierConfig | None = None
    waypoints: WaypointConfig | None = None
    parents: dict[str, str] = field(default_factory=dict)  # stage -> run folder it started from
