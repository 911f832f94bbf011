"""EkfSummary: one episode's EKF figures, as the meta files and the card record them."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from karnet_data.records import FloatArray
from karnet_data.stages.ekf.result import EkfResult


@dataclass(frozen=True, kw_only=True)
class EkfSummary:
    """The filter's own figures, and its error against simulator truth where the source has one."""

    fixes_used: int
    gnss_gaps: int
    longest_gnss_gap_s: float
    fix_residual_rms_m: float
    origin_lat_deg: float  # the ENU origin of ekf_corrected / ekf_predicted
    origin_lon_deg: float
    origin_alt_m: float
    position_rmse_m: float | None = None  # horizontal, over the truth frames
    speed_rmse_mps: float | None = None
    truth_frames: int = 0  # frames the two RMSEs average over: their weight when pooled


def summarise(result: EkfResult, estimate: FloatArray, truth: FloatArray | None) -> EkfSummary:
    """Summarise `result`; `estimate` (N, 4) are the frames written, `truth` (N, 4+) their truth or None."""
    lat, lon, alt = result.origin_lla
    base = EkfSummary(
        fixes_used=result.fixes_used,
        gnss_gaps=result.gnss_gaps,
        longest_gnss_gap_s=result.longest_gnss_gap_s,
        fix_residual_rms_m=result.fix_residual_rms_m,
        origin_lat_deg=lat,
        origin_lon_deg=lon,
        origin_alt_m=alt,
    )
    if truth is None or len(estimate) == 0:
        return base
    position_err2 = np.sum((estimate[:, :2] - truth[:, :2]) ** 2, axis=1)
    speed_err = np.linalg.norm(estimate[:, 2:], axis=1) - np.linalg.norm(truth[:, 2:], axis=1)
    return dataclasses.replace(
        base,
        position_rmse_m=float(np.sqrt(np.mean(position_err2))),
        speed_rmse_mps=float(np.sqrt(np.mean(speed_err**2))),
        truth_frames=len(estimate),
    )
