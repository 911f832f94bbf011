"""Which frozen network a classifier learns from, and the states it reads (for `train_classifier`).

`--karnet` (a karnet run): its KARNet and its normaliser, so the states come as in its training; `--ae`
(an ae run, `--input latent`): its autoencoder; `ekf`: no network, the dataset's states of `--state`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from karnet_data.format.dataset import Dataset
from karnet_models.autoencoder import AutoencoderConfig
from karnet_models.classifier import ActionClassifier, ClassifierConfig, ClassifierInput
from karnet_models.errors import RunError
from karnet_models.karnet import Fusion, KARNet, KARNetConfig
from karnet_models.training.config import RunConfig, Stage
from karnet_models.training.run_folder import load_checkpoint, load_weights, read_run_config
from karnet_models.windows import Normaliser, StateForm

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FeatureNetwork:
    """Where a classifier's frozen features come from."""

    karnet: KARNetConfig | None  # None for `ekf`
    normaliser: Normaliser  # the states the network (or the `ekf` input) reads
    parents: dict[str, str]
    weights: Callable[[ActionClassifier], None] | None = None  # loads the parent's weights


def feature_network(
    dataset: Dataset,
    input: ClassifierInput,
    *,
    karnet: Path | None,
    ae: Path | None,
    state: StateForm | None,
    stored: RunConfig | None,
) -> FeatureNetwork:
    """The frozen network of `--karnet` (a karnet run) or `--ae` (an ae run, `latent` only), or of the run
    being resumed; the `ekf` input reads the dataset's states of `state` (default paper)."""
    if input is ClassifierInput.EKF:
        form = state or (stored.data.normaliser.state if stored is not None else StateForm.PAPER)
        return FeatureNetwork(None, Normaliser.from_dataset(dataset, form), {})
    if ae is not None and input is ClassifierInput.LATENT:
        parent = read_run_config(ae, expect=Stage.AE, flag="--ae")
        form = state or StateForm.PAPER  # the latent reads no state; the form only names the windows
        ae_net = KARNetConfig(autoencoder=parent.autoencoder or AutoencoderConfig(), fusion=Fusion.NONE)
        return FeatureNetwork(
            ae_net,
            Normaliser.from_dataset(dataset, form),
            {"ae": str(ae)},
            lambda net: load_weights(_features_of(net).autoencoder, load_checkpoint(ae), ae),
        )
    if karnet is not None:
        # the frozen KARNet sees states normalised as in its own training: keep its normaliser
        parent = read_run_config(karnet, expect=Stage.KARNET, flag="--karnet")
        if parent.data.version_id != dataset.version_id:
            log.warning(
                "%s was trained on dataset %s, the classifier trains on %s",
                karnet, parent.data.version_id[:12], dataset.version_id[:12],
            )  # fmt: skip
        if state is not None and state is not parent.data.normaliser.state:
            raise RunError(
                f"--state {state}: the KARNet in {karnet} reads {parent.data.normaliser.state} states, "
                "and its features are what the classifier learns from; leave --state out or pass that one"
            )
        return FeatureNetwork(
            parent.karnet or KARNetConfig(),
            parent.data.normaliser,
            {"karnet": str(karnet)},
            lambda net: load_weights(_features_of(net), load_checkpoint(karnet), karnet),
        )
    if stored is not None:
        network = (stored.classifier or ClassifierConfig()).karnet
        return FeatureNetwork(network, stored.data.normaliser, stored.parents)
    flags = "--karnet (or --ae)" if input is ClassifierInput.LATENT else "--karnet"
    raise RunError(f"--input {input} needs {flags}: pass the --out of `karnet train karnet`")


def _features_of(net: ActionClassifier) -> KARNet:
    if net.features is None:
        raise RunError("this classifier input has no feature network")
    return net.features
