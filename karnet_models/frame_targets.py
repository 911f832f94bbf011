"""The driving targets of each frame as `windows` reads them (karnet_data.stages.targets), for the
waypoint stage."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pyarrow as pa


@dataclass(frozen=True)
class WindowTargets:
    """The driving targets per frame (karnet_data.stages.targets); NaN / -1 where null."""

    waypoints: npt.NDArray[np.float64]  # (N, 4) [x1, y1, x2, y2], m, in the car's frame at the frame
    speed_ahead_mps: npt.NDArray[np.float64]  # (N,)
    command: npt.NDArray[np.int64]  # (N,)

    @staticmethod
    def from_table(table: pa.Table) -> WindowTargets:
        waypoints = table["waypoints"].combine_chunks()
        # a copy: without nulls pyarrow hands out a read-only view of its buffer
        values = np.array(waypoints.values.to_numpy(zero_copy_only=False), np.float64).reshape(-1, 4)
        values[np.asarray(waypoints.is_null().to_numpy(zero_copy_only=False))] = np.nan
        speed = np.asarray(table["speed_ahead_mps"].to_numpy(zero_copy_only=False), np.float64)
        command = table["command"].fill_null(-1).to_numpy().astype(np.int64)
        return WindowTargets(values, speed, command)

    @staticmethod
    def concatenate(parts: list[WindowTargets]) -> WindowTargets:
        return WindowTargets(
            np.vstack([p.waypoints for p in parts]),
            np.concatenate([p.speed_ahead_mps for p in parts]),
            np.concatenate([p.command for p in parts]),
        )

    def valid(self) -> npt.NDArray[np.bool_]:
        """Frames whose targets are all present."""
        present = ~np.isnan(self.waypoints).any(axis=1) & ~np.isnan(self.speed_ahead_mps)
        return np.asarray(present & (self.command >= 0))
