"""The easy answers a classifier must beat: learning-free predictions on the same windows it is scored on.

- previous_action: the action of the frame before each window's last one, the newest action the car was
  seen doing (a driver's action changes slowly, so this is a strong answer at 20 Hz).
- state_rule: the action read off the window's last vehicle-frame state (`ego_corrected`) by physics,
  with nothing fitted: the road-wheel angle that gives the state's yaw rate ω at its speed v on a
  kinematic bicycle referenced midway between the axles, δ = atan(2 tan(asin(ω L / 2v))) (L the
  wheelbase), and the longitudinal acceleration as measured; both binned by the dataset's own action
  thresholds (`stages.actions.discretise`).

The wheelbase is the source's car: highway-env's kinematic vehicle (5 m, its Vehicle.LENGTH), the
Udacity Lincoln MKZ (2.85 m), another car 2.8 m.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from karnet_data.config import from_dict
from karnet_data.format.dataset import Dataset
from karnet_data.stages.actions import ActionConfig, discretise
from karnet_models.metrics import IntArray, classification_metrics, confusion_matrix
from karnet_models.windows import FrameIndex, StateForm, WindowDataset

WHEELBASE_M = {"highway": 5.0, "udacity": 2.85}
DEFAULT_WHEELBASE_M = 2.8
MIN_SPEED_MPS = 0.5  # below it a yaw rate says nothing about the wheel angle


def wheelbase_m(dataset: Dataset) -> float:
    source = dataset.recipe.source or {}
    return WHEELBASE_M.get(str(source.get("name")), DEFAULT_WHEELBASE_M)


def previous_action(windows: WindowDataset) -> IntArray:
    """Each window's prediction: the action of the frame before its last one."""
    return windows.previous_labels()


def state_rule(dataset: Dataset, windows: WindowDataset) -> IntArray:
    """Each window's prediction: the action its last frame's vehicle-frame state implies (module docstring)."""
    index = windows.index if windows.index.state is StateForm.EGO else FrameIndex(dataset, StateForm.EGO)
    ego = index.states[windows.starts + windows.window - 1, :4]  # raw ego_corrected: v, a_long, a_lat, ω
    speed = np.maximum(ego[:, 0], MIN_SPEED_MPS)
    half = wheelbase_m(dataset) / 2.0
    beta = np.arcsin(np.clip(ego[:, 3] * half / speed, -1.0, 1.0))
    steering = np.arctan(2.0 * np.tan(beta))
    return np.asarray(discretise(steering, ego[:, 1], _actions(dataset)), dtype=np.int64)


def _actions(dataset: Dataset) -> ActionConfig:
    """The action thresholds the dataset was labelled with (the defaults where none are recorded)."""
    recorded = (dataset.recipe.config or {}).get("actions")
    if recorded is None:
        return ActionConfig()
    return from_dict(ActionConfig, recorded, f"{dataset.where}: provenance.config.actions")


def learning_free_baselines(
    dataset: Dataset, windows: WindowDataset, true: IntArray, num_classes: int
) -> dict[str, Any]:
    """{name: scores and per-window predictions} of each baseline on `windows` (labelled `true`)."""
    out: dict[str, Any] = {}
    for name, predicted in (
        ("previous_action", previous_action(windows)),
        ("state_rule", state_rule(dataset, windows)),
    ):
        scores = classification_metrics(confusion_matrix(true, predicted, num_classes))
        out[name] = {k: scores[k] for k in ("accuracy", "balanced_accuracy", "macro_f1")}
        out[name]["predicted"] = predicted.tolist()
    return out
