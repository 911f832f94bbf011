"""Fine-tuning from a run: `karnet train STAGE --init RUN` starts a fresh run from RUN's weights.

RUN must be a run of the same stage whose model config equals the new run's, field by field (the
options left out are taken from RUN, see registry; the first field that differs is named in one line).
Before the first step its best.pt (else last.pt) replaces the weights the new run drew from its seed.
What a stage sets itself before training, from its own data or its parent flags, stays its own
(`OWN_STATE`): the autoencoder's mean-frame offset (its train split's mean frame), and a head's frozen
network (from --karnet / --ae: the cached features were computed with it) and feature scaling (from
those features). A KARNet given --ae beside --init takes its GRU from RUN and its autoencoder from --ae
(an autoencoder fine-tuned on the new data, say: the sim-to-real path of `reproduce --data`). A resumed run continues from its own last.pt; RUN is read only when a run starts.

The run records it in config.json as `init` (RUN's folder and its dataset version id) and in
`parents["init"]`. `loop.fit` calls `check_init` before it writes the run folder and `load_init` when
a run starts.
"""

from __future__ import annotations

from pathlib import Path

from torch import nn

from karnet_data.config import to_dict
from karnet_models.errors import RunError
from karnet_models.training.config import InitRef, M, RunConfig, Stage
from karnet_models.training.run_folder import (
    config_differences,
    load_checkpoint,
    load_weights,
    read_run_config,
)

# State-dict entries a fresh run sets before its first step and --init leaves as they are: a name, or a
# prefix ending in "." for a whole submodule.
OWN_STATE: dict[Stage, tuple[str, ...]] = {
    Stage.AE: ("mean_logit",),
    Stage.KARNET: (),  # its autoencoder, mean frame included, comes with RUN's (or from --ae when given)
    Stage.CLASSIFIER: ("features.", "feature_mean", "feature_std"),
    Stage.WAYPOINTS: ("features.", "feature_mean", "feature_std"),
}


def init_run(run: Path, stage: Stage) -> tuple[InitRef, RunConfig]:
    """`--init RUN` of a `stage` run: what the new run records, and RUN's config (the base of the options
    left out)."""
    parent = read_run_config(run, expect=stage, flag="--init")
    return InitRef(run=str(run), version_id=parent.data.version_id), parent


def init_model(init: InitRef, kind: type[M]) -> M:
    """The model config of the init run, as the stage's type."""
    return read_run_config(Path(init.run), flag="--init").model_of(kind)


def check_init(config: RunConfig) -> None:
    """A RunError in one line naming the first model field in which the init run differs from `config`."""
    if config.init is None:
        return
    parent = read_run_config(Path(config.init.run), expect=config.stage, flag="--init")
    differences = config_differences(to_dict(parent.model), to_dict(config.model), "this run:")
    if differences:
        raise RunError(
            f"--init {config.init.run}: its model differs from this run's in {differences[0]}; pass the "
            "options it was trained with (or leave them out), or train without --init"
        )


def load_init(model: nn.Module, config: RunConfig) -> None:
    """The init run's best.pt into `model`, but for the entries the stage set itself (`OWN_STATE`)."""
    if config.init is None:
        return
    run = Path(config.init.run)
    theirs = load_checkpoint(run)["model"]
    own = OWN_STATE[config.stage]
    if config.stage is Stage.KARNET and "ae" in config.parents:  # --ae beside --init: its autoencoder
        own = (*own, "autoencoder.")
    mine = model.state_dict()
    merged = {key: (mine[key] if _is_own(key, own) else theirs.get(key)) for key in mine}
    missing = [key for key, value in merged.items() if value is None]
    if missing:
        raise RunError(f"--init {run}: its checkpoint lacks {missing[0]}; train that run again")
    load_weights(model, {"model": merged}, run)


def _is_own(key: str, own: tuple[str, ...]) -> bool:
    return any(key == name or (name.endswith(".") and key.startswith(name)) for name in own)
