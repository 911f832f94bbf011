"""karnet_models: the KARNet world model, the heads trained on it, and their training.

The flow: `windows` reads T consecutive frames of one episode from a dataset's shards (with their
driving targets, `frame_targets`); `autoencoder` compresses a frame to a latent; `karnet` predicts the
next latent with a GRU, fused with the EKF state (none | early | late, paper or ego form); `features`
computes a head's frozen features once per split (`[l̂_{t+1}, l_t]`, the latent alone, or the states);
the heads are `classifier` (the driver's action) and `driving.waypoints` (waypoints and speed, driven by
`driving.policy` through a PID). `losses` holds the reconstruction losses, `metrics` and `quality`
the scores, `plots` the pictures, `errors` the package's errors.

`training` holds the stage registry (ae, karnet, classifier, waypoints) and the one loop every stage
shares; `evaluate` scores a classifier; `experiment` runs the paper's comparison and the closed-loop
tables above both libraries.

From Python: `open_dataset`, then `WindowDataset` (or `WindowDataset.at_seconds`) with a `Normaliser`, and
`collate_windows` for a torch DataLoader.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from karnet_data.format.dataset import open_dataset
    from karnet_models.windows import Normaliser, StateForm, WindowBatches, WindowDataset, collate_windows

__all__ = ["Normaliser", "StateForm", "WindowBatches", "WindowDataset", "collate_windows", "open_dataset"]

# Each name's module, imported on first use: `import karnet_models` stays free of torch (and `karnet --help`
# of the models).
_EXPORTS = {
    "Normaliser": "karnet_models.windows",
    "StateForm": "karnet_models.windows",
    "WindowBatches": "karnet_models.windows",
    "WindowDataset": "karnet_models.windows",
    "collate_windows": "karnet_models.windows",
    "open_dataset": "karnet_data.format.dataset",
}


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'karnet_models' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
