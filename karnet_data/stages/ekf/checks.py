"""What the EKF needs of its inputs, checked once before the filter runs; and the input diagnostics
(GNSS gaps, a gyro that reads zero) that the sources report too, defined here only."""

from __future__ import annotations

import logging

import numpy as np

from karnet_data.errors import SourceError
from karnet_data.records import (
    GNSS_COLUMNS,
    IMU_COLUMNS,
    IMU_ORIENTATION_COLUMNS,
    FloatArray,
    Int64Array,
    Stream,
)
from karnet_data.stages.ekf.config import NS_PER_S, EkfConfig

logger = logging.getLogger(__name__)


def check_sensors(imu: Stream | None, gnss: Stream | None, *, drive_id: str = "") -> None:
    """The EKF needs an IMU sample and two GNSS fixes; a stream that is None is absent."""
    where = f"{drive_id}: " if drive_id else ""
    gnss_name = "gnss" if gnss is None else gnss.name
    if gnss is None or len(gnss) == 0:
        raise SourceError(
            f"{where}{gnss_name} stream has no fix: the EKF needs at least 2 GNSS fixes for its origin, "
            "position and velocity; check the drive's GNSS topic, or leave this drive out"
        )
    if len(gnss) < 2:
        raise SourceError(
            f"{where}{gnss_name} stream has only 1 fix: the EKF needs at least 2 to estimate the "
            "initial velocity; leave this drive out or check the GNSS topic"
        )
    if imu is None or len(imu) == 0:
        raise SourceError(
            f"{where}{'imu' if imu is None else imu.name} stream is empty: the EKF predicts with IMU "
            "samples; check the IMU topic"
        )


def gnss_gaps(t_ns: Int64Array, max_gap_s: float) -> tuple[int, float]:
    """(fix-to-fix intervals longer than max_gap_s, the longest interval in s); (0, 0.0) under 2 fixes."""
    if len(t_ns) < 2:
        return 0, 0.0
    dt_ns = np.diff(t_ns)
    return int((dt_ns > round(max_gap_s * NS_PER_S)).sum()), float(dt_ns.max()) / NS_PER_S


def gyro_reads_zero(imu: Stream) -> bool:
    """Every angular rate is exactly 0: the IMU has no gyro (e.g. the Udacity CH03 drives)."""
    return len(imu) > 0 and not imu.values[:, 3:6].any()


def check_inputs(imu: Stream, gnss: Stream, frame_t_ns: Int64Array, config: EkfConfig) -> None:
    """Raise SourceError naming the stream, the sample and the fix; warn of a gyro that reads zero."""
    check_sensors(imu, gnss)
    if gnss.columns[:3] != GNSS_COLUMNS:
        raise SourceError(f"{gnss.name} columns {gnss.columns} must start with {GNSS_COLUMNS}")
    if imu.columns[:6] != IMU_COLUMNS:
        raise SourceError(f"{imu.name} columns {imu.columns} must start with {IMU_COLUMNS}")
    needs_q = config.attitude == "imu_orientation"
    if needs_q and imu.columns[6:10] != IMU_ORIENTATION_COLUMNS:
        raise SourceError(
            f"attitude='imu_orientation' needs the IMU columns {IMU_ORIENTATION_COLUMNS} after "
            f"{IMU_COLUMNS}, but {imu.name} has {imu.columns}: read the message orientation, or "
            "use attitude='gyro'"
        )
    imu_columns = imu.columns[:10] if needs_q else IMU_COLUMNS
    fix = "drop or interpolate those samples in the source before the EKF"
    _check_finite_values(imu, imu.values[:, : len(imu_columns)], imu_columns, fix)
    _check_finite_values(gnss, gnss.values[:, :3], GNSS_COLUMNS, "drop those fixes in the source")
    for name, t_ns in ((imu.name, imu.t_ns), (gnss.name, gnss.t_ns), ("frame", frame_t_ns)):
        _check_stamps(name, t_ns)
    if config.attitude == "gyro" and gyro_reads_zero(imu):
        logger.warning(
            "%s angular rate is exactly 0 on all %d samples: the gyro is probably missing and the "
            "heading will never change; use attitude='imu_orientation' if the IMU has an orientation",
            imu.name,
            len(imu),
        )


def _check_finite_values(stream: Stream, values: FloatArray, columns: tuple[str, ...], fix: str) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        row, col = (int(i) for i in np.argwhere(bad)[0])
        raise SourceError(
            f"{stream.name} stream has NaN or inf in {int(bad.any(axis=1).sum())} sample(s), first "
            f"at sample {row} (t_ns={int(stream.t_ns[row])}) in column {columns[col]!r}: {fix}"
        )


def _check_stamps(name: str, t_ns: Int64Array) -> None:
    if t_ns.dtype != np.int64:
        raise SourceError(f"{name} stamps must be int64 nanoseconds, got dtype {t_ns.dtype}")
    if len(t_ns) > 1 and not bool(np.all(np.diff(t_ns) > 0)):
        raise SourceError(
            f"{name} stamps are not strictly increasing: sort and de-duplicate them before the EKF"
        )
