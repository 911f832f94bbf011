"""Which frozen network a head learns from, the states it reads, and the weights it starts from (for the
classifier and waypoint stages, and any head to come).

`--karnet` (a karnet run): its KARNet and its normaliser, so the states come as in its training; `--ae`
(an ae run, `--input latent`): its autoencoder; `ekf`: no network, the dataset's states of `--state`.
A resumed run without them keeps the network it recorded, its weights coming back from last.pt.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from torch import nn

from karnet_data.format.dataset import Dataset
from karnet_models.autoencoder import AutoencoderConfig
from karnet_models.classifier import ClassifierConfig, ClassifierInput
from karnet_models.errors import RunError
from karnet_models.karnet import Fusion, KARNet, KARNetConfig
from karnet_models.training.config import LAST_CHECKPOINT, RunConfig, Stage
from karnet_models.training.run_folder import load_checkpoint, load_weights, read_run_config
from karnet_models.windows import Normaliser, StateForm

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FeatureNetwork:
    """Where a head's frozen features come from."""

    karnet: KARNetConfig | None  # None for `ekf`
    normaliser: Normaliser  # the states the network (or the `ekf` input) reads
    parents: dict[str, str]
    weights: Callable[[KARNet], None] | None = None  # loads the parent's weights into the frozen KARNet


def karnet_network(karnet: Path, parent: RunConfig) -> FeatureNetwork:
    """The frozen KARNet of the karnet run `parent` (read from `karnet`); it sees states normalised as in
    its own training, so its normaliser comes along."""
    return FeatureNetwork(
        parent.model_of(KARNetConfig),
        parent.data.normaliser,
        {"karnet": str(karnet)},
        lambda net: load_weights(net, load_checkpoint(karnet), karnet),
    )


def recorded_network(stored: RunConfig, karnet: KARNetConfig | None) -> FeatureNetwork:
    """The network a resumed run recorded (its weights are in its last.pt)."""
    return FeatureNetwork(karnet, stored.data.normaliser, stored.parents)


def feature_network(
    dataset: Dataset,
    input: ClassifierInput,
    *,
    karnet: Path | None,
    ae: Path | None,
    state: StateForm | None,
    stored: RunConfig | None,
) -> FeatureNetwork:
    """The classifier's frozen network: of `--karnet` (a karnet run) or `--ae` (an ae run, `latent` only),
    or of the run being resumed; the `ekf` input reads the dataset's states of `state` (default paper)."""
    if input is ClassifierInput.EKF:
        form = state or (stored.data.normaliser.state if stored is not None else StateForm.PAPER)
        return FeatureNetwork(None, Normaliser.from_dataset(dataset, form), {})
    if ae is not None and input is ClassifierInput.LATENT:
        parent = read_run_config(ae, expect=Stage.AE, flag="--ae")
        form = state or StateForm.PAPER  # the latent reads no state; the form only names the windows
        ae_net = KARNetConfig(autoencoder=parent.model_of(AutoencoderConfig), fusion=Fusion.NONE)
        return FeatureNetwork(
            ae_net,
            Normaliser.from_dataset(dataset, form),
            {"ae": str(ae)},
            lambda net: load_weights(net.autoencoder, load_checkpoint(ae), ae),
        )
    if karnet is not None:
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
        return karnet_network(karnet, parent)
    if stored is not None:
        return recorded_network(stored, stored.model_of(ClassifierConfig).karnet)
    flags = "--karnet (or --ae)" if input is ClassifierInput.LATENT else "--karnet"
    raise RunError(f"--input {input} needs {flags}: pass the --out of `karnet train karnet`")


def start_weights(
    net: nn.Module, frozen: KARNet | None, source: FeatureNetwork, out: Path, *, resume: bool
) -> None:
    """A head's starting weights: on resume its last.pt (the frozen weights it trained on too), else the
    parent's frozen network (`frozen`, the head's own copy); the head itself starts from its seed."""
    if resume and (out / LAST_CHECKPOINT).is_file():
        load_weights(net, load_checkpoint(out, LAST_CHECKPOINT), out)
    elif source.weights is not None and frozen is not None:
        source.weights(frozen)
    elif frozen is not None:
        raise RunError(f"{out}: no checkpoint to resume the frozen network from; pass --karnet again")
