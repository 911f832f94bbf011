"""`karnet train ae | karnet | classifier | waypoints | rl`: one module per stage, each thin over
karnet_models.training.registry, which resolves the options and trains (rl: over the experiment layer,
karnet_models.experiment.rl, since it drives the simulator).

torch is imported inside the commands, so `karnet --help` stays instant. Tunable options default to
None: a fresh run fills them from the paper's defaults, and `--resume` takes them from the run folder,
so only an option given on the command line can disagree with the run being resumed.
"""

from __future__ import annotations

from ..help_text import App
from .ae import train_ae
from .classifier import train_classifier
from .karnet import train_karnet
from .rl import train_rl
from .shared import ClassWeightsName, LatentName, StateName
from .waypoints import train_waypoints

__all__ = ["ClassWeightsName", "LatentName", "StateName", "app"]

app = App(
    help="Train the autoencoder, then KARNet from it, then the action classifier on a frozen KARNet.",
    no_args_is_help=True,
)
app.command("ae")(train_ae)
app.command("karnet")(train_karnet)
app.command("classifier")(train_classifier)
app.command("waypoints")(train_waypoints)
app.command("rl")(train_rl)
