"""Frozen features once per split: the same numbers as the classifier's own `extract`, cached by key."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from karnet_data.format.dataset import open_dataset
from karnet_models.autoencoder import AutoencoderConfig, Latent
from karnet_models.classifier import ActionClassifier, ClassifierConfig, ClassifierInput, in_features
from karnet_models.features import FEATURES_PATTERN, FeatureSet, SplitFeatures, cached, split_features
from karnet_models.karnet import Fusion, KARNetConfig
from karnet_models.metrics import ClassWeights, class_weights
from karnet_models.windows import Normaliser, StateForm, WindowDataset, collate_windows
from tests.karnet_models.tiny_dataset import write_tiny_dataset

WINDOW = 4
SMALL_AE = AutoencoderConfig(widths=(4, 8, 8), latent=Latent.SPATIAL)  # 32 px frames


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("features") / "dataset", image_size=32)


def _classifier(kind: ClassifierInput, state: StateForm = StateForm.EGO) -> ActionClassifier:
    torch.manual_seed(0)
    karnet = KARNetConfig(autoencoder=SMALL_AE, fusion=Fusion.LATE, state=state)
    config = ClassifierConfig(
        input=kind,
        in_features=in_features(kind, karnet, WINDOW),
        karnet=None if kind is ClassifierInput.EKF else karnet,
    )
    return ActionClassifier(config).eval()


@pytest.mark.parametrize("kind", list(ClassifierInput))
def test_features_once_per_split_equal_the_classifiers_extract_on_each_window(
    data: Path, tmp_path: Path, kind: ClassifierInput
) -> None:
    dataset = open_dataset(data)
    normaliser = Normaliser.from_dataset(dataset, StateForm.EGO)
    model = _classifier(kind)
    once = split_features(
        model.frozen, dataset, "train", window=WINDOW, normaliser=normaliser, cache_dir=tmp_path
    )
    windows = WindowDataset(dataset, "train", window=WINDOW, normaliser=normaliser, image_size=32)
    batch = collate_windows([windows[i] for i in range(len(windows))])
    with torch.no_grad():
        direct = model.extract(batch["frames"].float() / 255.0, batch["state_c"], batch["state_p"])
    assert once.features.shape == direct.shape == (len(windows), model.config.in_features)
    torch.testing.assert_close(once.features, direct, rtol=1e-5, atol=1e-5)
    assert once.labels.tolist() == batch["label"].tolist()
    assert (tmp_path / FEATURES_PATTERN.format(split="train")).is_file()


def test_the_cache_is_reused_for_the_same_key_and_recomputed_for_another(tmp_path: Path) -> None:
    path, calls = tmp_path / "features-val.pt", []

    def make() -> SplitFeatures:
        calls.append(1)
        return SplitFeatures("val", torch.full((3, 2), float(len(calls))), torch.tensor([0, 1, 2]))

    first = cached(path, {"weights_sha256": "a", "split": "val"}, make)
    again = cached(path, {"weights_sha256": "a", "split": "val"}, make)
    assert len(calls) == 1 and torch.equal(first.features, again.features)
    other = cached(path, {"weights_sha256": "b", "split": "val"}, make)
    assert len(calls) == 2 and float(other.features[0, 0]) == 2.0


def test_other_frozen_weights_or_another_state_form_give_other_features(data: Path, tmp_path: Path) -> None:
    dataset = open_dataset(data)
    model = _classifier(ClassifierInput.KARNET)
    ego = Normaliser.from_dataset(dataset, StateForm.EGO)
    first = split_features(model.frozen, dataset, "val", window=WINDOW, normaliser=ego, cache_dir=tmp_path)
    assert model.features is not None
    with torch.no_grad():
        model.features.fc_out.bias.add_(1.0)  # as if the KARNet checkpoint had changed
    second = split_features(model.frozen, dataset, "val", window=WINDOW, normaliser=ego, cache_dir=tmp_path)
    assert not torch.equal(first.features, second.features)  # recomputed, not read back stale
    paper = _classifier(ClassifierInput.EKF, StateForm.PAPER)
    states = Normaliser.from_dataset(dataset, StateForm.PAPER)
    third = split_features(paper.frozen, dataset, "val", window=WINDOW, normaliser=states, cache_dir=tmp_path)
    assert third.features.shape[1] == WINDOW * 8


def test_balanced_class_weights_are_n_over_k_n_c_and_zero_for_absent_classes() -> None:
    labels = np.array([0, 0, 0, 1, 2, 2], dtype=np.int64)  # N = 6, K = 3 classes present of 5
    weights = class_weights(labels, ClassWeights.BALANCED, num_classes=5)
    assert weights == pytest.approx([6 / (3 * 3), 6 / (3 * 1), 6 / (3 * 2), 0.0, 0.0])
    assert float((weights[labels]).mean()) == pytest.approx(1.0)  # the weights average 1 per sample
    assert class_weights(labels, ClassWeights.NONE, num_classes=5).tolist() == [1.0] * 5


def test_a_feature_set_is_shuffled_window_by_window() -> None:
    features = FeatureSet(SplitFeatures("train", torch.zeros(10, 2), torch.arange(10)), where="x")
    assert features.groups().tolist() == list(range(10))
    assert features[3]["label"] == 3
    with pytest.raises(Exception, match="x: 10 window\\(s\\), one batch needs 11"):
        features.require(11, "one batch")
