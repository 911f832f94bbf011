"""The stage registry: one row per stage, options resolved against a resumed run (given > recorded >
default), one model config per RunConfig in the on-disk form of before, frozen features for any head."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from karnet_data.errors import ConfigError
from karnet_data.format.dataset import open_dataset
from karnet_models.autoencoder import AutoencoderConfig, Latent
from karnet_models.classifier import ActionClassifier, ClassifierConfig, ClassifierInput
from karnet_models.driving.waypoints import WaypointConfig, WaypointNet
from karnet_models.errors import RunError
from karnet_models.features import FEATURES_PATTERN, window_features
from karnet_models.karnet import Fusion, KARNetConfig
from karnet_models.metrics import ClassWeights
from karnet_models.training import registry
from karnet_models.training.config import (
    MODEL_CONFIGS,
    MODEL_KEYS,
    DataRef,
    ModelConfig,
    RunConfig,
    Stage,
    TrainConfig,
)
from karnet_models.training.run_folder import config_dict, config_from_dict
from karnet_models.windows import Normaliser, StateForm, WindowDataset
from tests.karnet_models.tiny_dataset import EpisodeSpec, write_tiny_dataset

SMALL_AE = AutoencoderConfig(widths=(4, 8, 8), latent=Latent.SPATIAL)  # 32 px
KARNET = KARNetConfig(autoencoder=SMALL_AE, fusion=Fusion.LATE, state=StateForm.EGO)
DATA = DataRef(
    path="/d", version_id="v", recipe_id="r", normaliser=Normaliser(mean=(0.0,) * 8, std=(1.0,) * 8)
)
MODELS: dict[Stage, ModelConfig] = {
    Stage.AE: SMALL_AE,
    Stage.KARNET: KARNET,
    Stage.CLASSIFIER: ClassifierConfig(karnet=KARNET, class_weights=ClassWeights.NONE),
    Stage.WAYPOINTS: WaypointConfig(karnet=KARNET),
}


def _run(stage: Stage, **train: object) -> RunConfig:
    config = TrainConfig(**train)  # type: ignore[arg-type]
    return RunConfig(stage=stage, train=config, data=DATA, model=MODELS[stage], parents={"ae": "/a"})


def test_every_stage_has_a_model_config_a_key_and_a_registry_row() -> None:
    assert set(registry.STAGES) == set(MODEL_CONFIGS) == set(MODEL_KEYS) == set(Stage)
    for stage, entry in registry.STAGES.items():
        assert entry.options.stage is stage


@pytest.mark.parametrize("stage", list(Stage))
def test_every_stage_s_model_is_built_from_its_run_config(stage: Stage) -> None:
    model = registry.build_model(_run(stage))  # a waypoints run raised KeyError before the registry
    assert isinstance(model, torch.nn.Module) and model.config == MODELS[stage]


@pytest.mark.parametrize("stage", list(Stage))
def test_a_run_config_keeps_the_form_with_one_key_per_stage_and_reads_back(stage: Stage) -> None:
    config = _run(stage)
    data = config_dict(config)
    assert list(data) == [
        "stage",
        "train",
        "data",
        "autoencoder",
        "karnet",
        "classifier",
        "waypoints",
        "parents",
    ]
    assert [k for k in MODEL_KEYS.values() if data[k] is not None] == [MODEL_KEYS[stage]]
    assert config_from_dict(data, "x") == config


def test_a_null_model_reads_as_the_stage_defaults_and_a_wrong_one_is_refused() -> None:
    data = config_dict(_run(Stage.KARNET)) | {"karnet": None}
    assert config_from_dict(data, "x").model == KARNetConfig()
    with pytest.raises(ConfigError, match="unknown key"):
        config_from_dict(data | {"model": {}}, "x")
    with pytest.raises(ConfigError, match="a karnet run holds a KARNetConfig, got AutoencoderConfig"):
        RunConfig(stage=Stage.KARNET, train=TrainConfig(), data=DATA, model=SMALL_AE)
    with pytest.raises(TypeError):
        _run(Stage.AE).model_of(KARNetConfig)


def test_max_steps_alone_drops_epochs_for_a_fresh_run_but_not_for_a_resumed_one() -> None:
    given = registry.TrainOptions(max_steps=5, lr=0.01)
    fresh = given.resolve(None)
    assert (fresh.epochs, fresh.max_steps, fresh.lr, fresh.batch_size) == (None, 5, 0.01, 64)
    resumed = given.resolve(TrainConfig(epochs=3, batch_size=8))
    assert (resumed.epochs, resumed.max_steps, resumed.batch_size) == (3, 5, 8)


def test_a_given_option_wins_over_the_recorded_one_which_wins_over_the_default() -> None:
    recorded = _run(Stage.KARNET, seed=4)
    job = registry.KARNetOptions().resolve(recorded)
    assert (job.fusion, job.state, job.train.seed) == (Fusion.LATE, StateForm.EGO, 4)
    job = registry.KARNetOptions(fusion=Fusion.NONE, train=registry.TrainOptions(seed=1)).resolve(recorded)
    assert (job.fusion, job.state, job.train.seed) == (Fusion.NONE, StateForm.EGO, 1)
    fresh = registry.KARNetOptions().resolve(None)
    assert (fresh.fusion, fresh.state) == (Fusion.EARLY, StateForm.PAPER)
    classifier = registry.ClassifierOptions().resolve(_run(Stage.CLASSIFIER))
    assert (classifier.input, classifier.class_weights) == (ClassifierInput.KARNET, ClassWeights.NONE)
    assert (
        registry.ClassifierOptions(input=ClassifierInput.EKF).resolve(None).class_weights
        is ClassWeights.BALANCED
    )


def test_the_autoencoder_s_widths_set_its_size_and_a_resume_keeps_the_recorded_model() -> None:
    assert registry.AutoencoderOptions(widths=(4, 8, 16)).resolve(None).model.image_size == 32
    assert registry.AutoencoderOptions(image_size=64).resolve(None).model.widths == (8, 16, 32, 64)
    assert registry.AutoencoderOptions().resolve(_run(Stage.AE)).model == SMALL_AE
    again = registry.AutoencoderOptions(mean_offset=False).resolve(_run(Stage.AE)).model
    assert again.widths == SMALL_AE.widths and again.latent is Latent.SPATIAL and not again.mean_offset


def test_resolve_reads_the_run_in_out_only_when_resuming(tmp_path: Path) -> None:
    assert registry.resolve(registry.WaypointOptions(), tmp_path, resume=True).train == TrainConfig()
    (tmp_path / "config.json").write_text('{"config": {"stage": "ae"}}')
    with pytest.raises(RunError, match="unreadable run config"):
        registry.resolve(registry.AutoencoderOptions(), tmp_path, resume=True)
    assert (
        registry.resolve(registry.AutoencoderOptions(), tmp_path, resume=False).model == AutoencoderConfig()
    )


def test_frozen_features_do_not_depend_on_the_head_that_holds_the_karnet(tmp_path: Path) -> None:
    episodes = (EpisodeSpec("ep-000", (("train", 40),)), EpisodeSpec("ep-001", (("validation", 36),)))
    dataset = open_dataset(write_tiny_dataset(tmp_path / "data", episodes, image_size=32, targets=True))
    torch.manual_seed(0)
    classifier = ActionClassifier(ClassifierConfig(in_features=2 * SMALL_AE.latent_dim, karnet=KARNET)).eval()
    waypoints = WaypointNet(WaypointConfig(in_features=2 * SMALL_AE.latent_dim, karnet=KARNET)).eval()
    assert classifier.features is not None and waypoints.features is not None
    waypoints.features.load_state_dict(classifier.features.state_dict())
    normaliser = Normaliser.from_dataset(dataset, StateForm.EGO)
    windows = WindowDataset(dataset, "train", window=4, normaliser=normaliser, images=False, targets=True)
    kwargs = {"normaliser": normaliser}
    heads = [window_features(net.frozen, dataset, windows, cache_dir=tmp_path / name, **kwargs)
             for name, net in (("c", classifier), ("w", waypoints))]  # fmt: skip
    assert len(windows) and torch.equal(heads[0].features, heads[1].features)
    stored = torch.load(tmp_path / "w" / FEATURES_PATTERN.format(split="train"), weights_only=True)
    assert '"targets": true' in stored["key"]  # the cache says which windows it holds
