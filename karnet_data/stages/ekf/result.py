"""What one drive's offline EKF gives: per-frame corrected and predicted states and its GNSS summary.

`stages.observe.run_ekf` fills it (the filter itself is `online.OnlineEkf`); frames and state: see
`karnet_data.stages.ekf.filter`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from karnet_data.records import FloatArray, Int64Array, Stream
from karnet_data.stages.ekf.config import NS_PER_S, EkfConfig

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class EkfResult:
    """Per-frame filter output and the drive's GNSS summary."""

    corrected: FloatArray  # (N, 4) [east_m, north_m, v_east_mps, v_north_mps] at the frame; NaN before init
    predicted: FloatArray  # (N, 4) corrected[k] propagated one camera period ahead by the motion model
    origin_lla: tuple[float, float, float]  # the first GNSS fix: the ENU origin
    fixes_used: int  # the initialising pair plus every fix applied as an update
    gnss_gaps: int  # fix-to-fix intervals longer than config.gnss_gap_s, whole stream
    longest_gnss_gap_s: float
    fix_residual_rms_m: float  # horizontal, posterior at each update fix; 0.0 without updates


def log_summary(
    imu: Stream, gnss: Stream, frame_t_ns: Int64Array, result: EkfResult, config: EkfConfig
) -> None:
    logger.info(
        "EKF (%s): %d IMU samples, %d of %d fixes used, %d frame(s) before initialisation, "
        "fix residual RMS %.2f m, %d GNSS gap(s) over %.1f s (longest %.1f s)",
        config.attitude,
        len(imu),
        result.fixes_used,
        len(gnss),
        int(np.isnan(result.corrected[:, 0]).sum()),
        result.fix_residual_rms_m,
        result.gnss_gaps,
        config.gnss_gap_s,
        result.longest_gnss_gap_s,
    )
    if len(frame_t_ns) == 0:
        return
    for name, t_ns in ((imu.name, imu.t_ns), (gnss.name, gnss.t_ns)):
        beyond_s = (int(frame_t_ns[-1]) - int(t_ns[-1])) / NS_PER_S
        if beyond_s > config.gnss_gap_s:
            logger.warning(
                "the last frame is %.1f s after the last %s sample: those frames are dead reckoning",
                beyond_s,
                name,
            )
