"""The training stages in one table: how each stage's options meet a resumed run, and what it builds.

A command hands over a stage's `...Options`: the options as given, None where one was left out.
`resolve` fills the rest from the run being resumed (its config.json, with --resume) or else from the
defaults, a given option always winning, into the stage's `...Job`; `Job.run` trains it through the
stage's entry point (stages.py, waypoints.py). `build_model` rebuilds the model of any run's RunConfig.

A new stage (RL, DAgger): a `Stage` member with its model config and key (config.MODEL_CONFIGS,
MODEL_KEYS), its Task and entry point in a module of its own, and here its Options, its Job and a row
of STAGES.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol, TypeVar

from torch import nn

from karnet_models.autoencoder import Autoencoder, AutoencoderConfig, Latent, widths_for
from karnet_models.classifier import ActionClassifier, ClassifierConfig, ClassifierInput
from karnet_models.driving.waypoints import WaypointNet
from karnet_models.karnet import Fusion, KARNet, KARNetConfig, Predict
from karnet_models.losses import Loss
from karnet_models.metrics import ClassWeights
from karnet_models.training.config import HEAD_WEIGHT_DECAY, InitRef, RunConfig, Stage, TrainConfig
from karnet_models.training.finetune import init_run
from karnet_models.training.loop import FitResult, ProgressFn
from karnet_models.training.run_folder import resumed_config
from karnet_models.training.stages import Runtime, train_autoencoder, train_classifier, train_karnet
from karnet_models.training.waypoints import train_waypoints
from karnet_models.windows import StateForm


class Job(Protocol):
    """A stage with every setting resolved, ready to train into `out`."""

    def run(
        self, data: Path, out: Path, *, runtime: Runtime, resume: bool, on_progress: ProgressFn | None
    ) -> FitResult: ...


J = TypeVar("J", bound=Job, covariant=True)


class StageOptions(Protocol[J]):
    """A stage's options as given (None: left out)."""

    stage: ClassVar[Stage]

    def resolve(self, recorded: RunConfig | None) -> J: ...


def resolve(options: StageOptions[J], out: Path, *, resume: bool) -> J:
    """`options` completed from the run in `out` when resuming one, else from the defaults."""
    return options.resolve(resumed_config(out, options.stage, resume))


# ---- the options every stage shares ------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class TrainOptions:
    """TrainConfig's options as given; None: the resumed run's value, else the default."""

    epochs: int | None = None
    max_steps: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    seed: int | None = None
    window: int | None = None
    loss: Loss | None = None
    checkpoint_every: int | None = None
    eval_every: int | None = None
    horizon: int | None = None
    freeze_autoencoder: bool | None = None
    reconstruction_weight: float | None = None
    latent_loss: bool | None = None
    relative_loss: bool | None = None
    weight_decay: float | None = None

    def resolve(self, recorded: TrainConfig | None) -> TrainConfig:
        given: dict[str, Any] = {
            f.name: value for f in dataclasses.fields(self) if (value := getattr(self, f.name)) is not None
        }
        if "max_steps" in given and "epochs" not in given and recorded is None:
            given["epochs"] = None  # --max-steps alone: as many epochs as those steps take
        return dataclasses.replace(recorded or TrainConfig(), **given)


def _train(options: TrainOptions, recorded: RunConfig | None) -> TrainConfig:
    return options.resolve(recorded.train if recorded is not None else None)


def _start(
    init: Path | None, recorded: RunConfig | None, stage: Stage
) -> tuple[InitRef | None, RunConfig | None]:
    """The run of `--init` (or the one a resumed run recorded), and the config whose model the options
    left out come from: the resumed run's, else the init run's (so `--init RUN` alone agrees with RUN),
    else None (the defaults). Training options never come from the init run."""
    if init is None:
        return (recorded.init if recorded is not None else None), recorded
    ref, parent = init_run(init, stage)
    return ref, recorded or parent


KARNET_RECONSTRUCTION_WEIGHT = 1.0  # a fresh KARNet run's, where its autoencoder is not frozen


# ---- ae ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class AutoencoderJob:
    train: TrainConfig
    model: AutoencoderConfig
    init: InitRef | None = None

    def run(
        self, data: Path, out: Path, *, runtime: Runtime, resume: bool, on_progress: ProgressFn | None
    ) -> FitResult:
        return train_autoencoder(
            data, out, train=self.train, model=self.model, runtime=runtime, resume=resume,
            on_progress=on_progress, init=self.init,
        )  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class AutoencoderOptions:
    stage: ClassVar[Stage] = Stage.AE
    train: TrainOptions = field(default_factory=TrainOptions)
    image_size: int | None = None
    widths: tuple[int, ...] | None = None
    latent: Latent | None = None
    mean_offset: bool | None = None
    init: Path | None = None

    def resolve(self, recorded: RunConfig | None) -> AutoencoderJob:
        """The paper's autoencoder (or the resumed run's) with the options given. Widths alone set the
        size (one per halving down to 4x4); a size alone takes the paper's last widths (the base's own
        where the size is the base's)."""
        train = _train(self.train, recorded)
        init, based = _start(self.init, recorded, self.stage)
        base = based.model_of(AutoencoderConfig) if based is not None else AutoencoderConfig()
        given, size = self.widths, self.image_size
        if size is None:
            size = 4 << len(given) if given else base.image_size
        changes: dict[str, Any] = {
            "widths": widths_for(size, given or (base.widths if size == base.image_size else None))
        }
        if self.latent is not None:
            changes["latent"] = self.latent
        if self.mean_offset is not None:
            changes["mean_offset"] = self.mean_offset
        model = dataclasses.replace(base, image_size=0, **changes)  # 0: the size follows the widths
        return AutoencoderJob(train=train, model=model, init=init)


# ---- karnet ------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class KARNetJob:
    train: TrainConfig
    ae: Path | None  # None: resumed, the recorded autoencoder
    fusion: Fusion
    state: StateForm
    predict: Predict = Predict.CHANGE
    init: InitRef | None = None

    def run(
        self, data: Path, out: Path, *, runtime: Runtime, resume: bool, on_progress: ProgressFn | None
    ) -> FitResult:
        return train_karnet(
            data, out, ae=self.ae, fusion=self.fusion, state=self.state, predict=self.predict,
            train=self.train, runtime=runtime, resume=resume, on_progress=on_progress, init=self.init,
        )  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class KARNetOptions:
    stage: ClassVar[Stage] = Stage.KARNET
    train: TrainOptions = field(default_factory=TrainOptions)
    ae: Path | None = None
    fusion: Fusion | None = None
    state: StateForm | None = None
    predict: Predict | None = None
    init: Path | None = None

    def resolve(self, recorded: RunConfig | None) -> KARNetJob:
        init, based = _start(self.init, recorded, self.stage)
        base = based.model_of(KARNetConfig) if based is not None else KARNetConfig()
        train = _train(self.train, recorded)
        if recorded is None and self.train.reconstruction_weight is None and not train.freeze_autoencoder:
            # a fresh run whose autoencoder learns along keeps to its pictures (karnet_step)
            train = dataclasses.replace(train, reconstruction_weight=KARNET_RECONSTRUCTION_WEIGHT)
        return KARNetJob(
            train=train,
            ae=self.ae,
            fusion=self.fusion if self.fusion is not None else base.fusion,
            state=self.state if self.state is not None else base.state,
            predict=self.predict if self.predict is not None else base.predict,
            init=init,
        )


# ---- classifier --------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class ClassifierJob:
    train: TrainConfig
    karnet: Path | None
    ae: Path | None
    input: ClassifierInput
    state: StateForm | None  # None: the frozen KARNet's form (paper for `ekf`); see training.frozen
    class_weights: ClassWeights
    label_ahead_s: float = 0.0
    init: InitRef | None = None

    def run(
        self, data: Path, out: Path, *, runtime: Runtime, resume: bool, on_progress: ProgressFn | None
    ) -> FitResult:
        return train_classifier(
            data, out, karnet=self.karnet, ae=self.ae, input=self.input, state=self.state,
            class_weights=self.class_weights, label_ahead_s=self.label_ahead_s, train=self.train,
            runtime=runtime, resume=resume, on_progress=on_progress, init=self.init,
        )  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class ClassifierOptions:
    stage: ClassVar[Stage] = Stage.CLASSIFIER
    train: TrainOptions = field(default_factory=TrainOptions)
    karnet: Path | None = None
    ae: Path | None = None
    input: ClassifierInput | None = None
    state: StateForm | None = None
    class_weights: ClassWeights | None = None
    label_ahead_s: float | None = None
    init: Path | None = None

    def resolve(self, recorded: RunConfig | None) -> ClassifierJob:
        init, based = _start(self.init, recorded, self.stage)
        base = based.model_of(ClassifierConfig) if based is not None else ClassifierConfig()
        train = _train(self.train, recorded)
        if recorded is None and self.train.weight_decay is None:
            train = dataclasses.replace(train, weight_decay=HEAD_WEIGHT_DECAY)
        return ClassifierJob(
            train=train,
            karnet=self.karnet,
            ae=self.ae,
            input=self.input if self.input is not None else base.input,
            state=self.state,
            class_weights=self.class_weights if self.class_weights is not None else base.class_weights,
            label_ahead_s=self.label_ahead_s if self.label_ahead_s is not None else base.label_ahead_s,
            init=init,
        )


# ---- waypoints ---------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class WaypointJob:
    train: TrainConfig
    karnet: Path | None  # None: resumed, the recorded KARNet, or the states alone of `state`
    state: StateForm | None = None
    init: InitRef | None = None
    states: Path | None = None  # a states-alone run: the fused head's state branch starts as it

    def run(
        self, data: Path, out: Path, *, runtime: Runtime, resume: bool, on_progress: ProgressFn | None
    ) -> FitResult:
        return train_waypoints(  # precomputed features in memory: no loader workers to start
            data, out, karnet=self.karnet, train=self.train, state=self.state, device=runtime.device,
            resume=resume, on_progress=on_progress, init=self.init, states=self.states,
        )  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class WaypointOptions:
    stage: ClassVar[Stage] = Stage.WAYPOINTS
    train: TrainOptions = field(default_factory=TrainOptions)
    karnet: Path | None = None
    state: StateForm | None = None  # without karnet: the EKF states alone, in this form
    init: Path | None = None
    states: Path | None = None

    def resolve(self, recorded: RunConfig | None) -> WaypointJob:
        init, _ = _start(self.init, recorded, self.stage)
        return WaypointJob(
            train=_train(self.train, recorded), karnet=self.karnet, state=self.state, init=init,
            states=self.states,
        )  # fmt: skip


# ---- the table -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StageEntry:
    options: type[StageOptions[Any]]
    build: Callable[[Any], nn.Module]  # the stage's model config -> its untrained model


STAGES: dict[Stage, StageEntry] = {
    Stage.AE: StageEntry(AutoencoderOptions, Autoencoder),
    Stage.KARNET: StageEntry(KARNetOptions, KARNet),
    Stage.CLASSIFIER: StageEntry(ClassifierOptions, ActionClassifier),
    Stage.WAYPOINTS: StageEntry(WaypointOptions, WaypointNet),
}


def build_model(config: RunConfig) -> nn.Module:
    """The model of a run, untrained; load its weights with `load_weights`."""
    return STAGES[config.stage].build(config.model)
