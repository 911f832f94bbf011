"""Per-column statistics of the train split, merged from per-episode partials in a fixed order.

Partials are (count, mean, M2, min, max) so they merge exactly (Chan et al.) whatever the number of
workers; the merge always runs in sorted episode order, so the floats are bit-identical too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from karnet_data.records import FloatArray


@dataclass(frozen=True)
class Moments:
    count: int
    mean: float
    m2: float
    min: float
    max: float

    @staticmethod
    def of(values: FloatArray) -> Moments:
        values = values[~np.isnan(values)]
        if len(values) == 0:
            return Moments(0, 0.0, 0.0, math.inf, -math.inf)
        mean = float(values.mean())
        return Moments(
            len(values), mean, float(((values - mean) ** 2).sum()), float(values.min()), float(values.max())
        )

    def merge(self, other: Moments) -> Moments:
        if other.count == 0:
            return self
        if self.count == 0:
            return other
        n = self.count + other.count
        delta = other.mean - self.mean
        mean = self.mean + delta * other.count / n
        m2 = self.m2 + other.m2 + delta * delta * self.count * other.count / n
        return Moments(n, mean, m2, min(self.min, other.min), max(self.max, other.max))

    def summary(self) -> dict[str, float | int | None]:
        if self.count == 0:
            return {"count": 0, "mean": None, "std": None, "min": None, "max": None}
        return {
            "count": self.count,
            "mean": self.mean,
            "std": math.sqrt(self.m2 / self.count),
            "min": self.min,
            "max": self.max,
        }


def column_moments(columns: dict[str, FloatArray]) -> dict[str, Moments]:
    """Moments of each named column; 2-D columns expand to `name[i]`."""
    out: dict[str, Moments] = {}
    for name, values in columns.items():
        if values.ndim == 1:
            out[name] = Moments.of(values)
        else:
            for i in range(values.shape[1]):
                out[f"{name}[{i}]"] = Moments.of(values[:, i])
    return out


def merge_all(partials: list[dict[str, Moments]]) -> dict[str, Moments]:
    """Merge per-episode partials in list order (callers pass sorted episode order)."""
    merged: dict[str, Moments] = {}
    for partial in partials:
        for name, moments in partial.items():
            merged[name] = merged[name].merge(moments) if name in merged else moments
    return merged
