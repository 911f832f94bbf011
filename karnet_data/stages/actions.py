"""Nine action classes from continuous steering and acceleration.

`class = 3 * steering_bin + accel_bin`, each bin ordered negative, zero, positive. A value is binned by
thresholds that default to the midpoints between the centres (nearest centre); 0.0 is simply "zero",
never special-cased (the published code labelled exactly 0.0 "full left").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from karnet_data.errors import ConfigError
from karnet_data.records import FloatArray

BIN_NAMES = ("negative", "zero", "positive")
STEERING_WORDS = ("right", "straight", "left")  # positive steering turns left (ROS convention)
ACCEL_WORDS = ("brake", "keep", "accelerate")


@dataclass(frozen=True, kw_only=True)
class ActionConfig:
    steering_centres_rad: tuple[float, float, float] = (-0.2, 0.0, 0.2)
    accel_centres_mps2: tuple[float, float, float] = (-3.0, 0.0, 3.0)
    # (low, high): below low is negative, above high positive. None: midpoints of the centres.
    steering_thresholds_rad: tuple[float, float] | None = None
    accel_thresholds_mps2: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        for name in ("steering", "accel"):
            low, high = self.thresholds(name)
            if not low < high:
                raise ConfigError(f"{name} thresholds must satisfy low < high, got ({low}, {high})")

    def thresholds(self, name: str) -> tuple[float, float]:
        explicit = getattr(self, f"{name}_thresholds_{'rad' if name == 'steering' else 'mps2'}")
        if explicit is not None:
            return (float(explicit[0]), float(explicit[1]))
        c = getattr(self, f"{name}_centres_{'rad' if name == 'steering' else 'mps2'}")
        return ((c[0] + c[1]) / 2.0, (c[1] + c[2]) / 2.0)


def to_bins(values: FloatArray, thresholds: tuple[float, float]) -> npt.NDArray[np.int8]:
    """0 below the low threshold, 2 above the high one, 1 between (inclusive)."""
    low, high = thresholds
    bins = np.ones(values.shape, dtype=np.int8)
    bins[values < low] = 0
    bins[values > high] = 2
    return bins


def discretise(
    steering_rad: FloatArray, accel_mps2: FloatArray, config: ActionConfig
) -> npt.NDArray[np.int8]:
    """Action class 0..8 for each (steering, acceleration) pair."""
    if np.isnan(steering_rad).any() or np.isnan(accel_mps2).any():
        raise ValueError("discretise got NaN: drop those frames at alignment, never label them")
    steer = to_bins(steering_rad, config.thresholds("steering"))
    accel = to_bins(accel_mps2, config.thresholds("accel"))
    return (3 * steer + accel).astype(np.int8)


def class_table() -> list[dict[str, object]]:
    """The nine classes with their bins and words, for info.json, the card and reports."""
    table: list[dict[str, object]] = []
    for s in range(3):
        for a in range(3):
            table.append(
                {
                    "class": 3 * s + a,
                    "steering_bin": BIN_NAMES[s],
                    "accel_bin": BIN_NAMES[a],
                    "label": f"{STEERING_WORDS[s]}+{ACCEL_WORDS[a]}",
                }
            )
    return table
