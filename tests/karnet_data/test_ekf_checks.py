"""ekf.checks and ekf.summary: the one definition of a GNSS gap, a zero gyro and the sensors the EKF needs."""

from __future__ import annotations

import numpy as np
import pytest

from karnet_data.errors import SourceError
from karnet_data.records import GNSS_COLUMNS, IMU_COLUMNS, Stream
from karnet_data.stages.ekf import EkfResult, check_sensors, gnss_gaps, gyro_reads_zero, summarise


def imu(rates: list[float]) -> Stream:
    values = np.zeros((len(rates), 6))
    values[:, 5] = rates
    return Stream("imu", np.arange(len(rates), dtype=np.int64), values, IMU_COLUMNS)


def test_gnss_gaps_counts_intervals_longer_than_the_limit_and_the_longest() -> None:
    t_ns = np.array([0, 1, 2, 5, 6, 9], dtype=np.int64) * 1_000_000_000
    assert gnss_gaps(t_ns, 2.0) == (2, 3.0)
    assert gnss_gaps(t_ns, 3.0) == (0, 3.0)  # an interval equal to the limit is no gap


def test_gnss_gaps_of_fewer_than_two_fixes_is_none() -> None:
    assert gnss_gaps(np.zeros(1, np.int64), 2.0) == (0, 0.0)


def test_a_gyro_reads_zero_only_when_every_rate_is_exactly_zero() -> None:
    assert gyro_reads_zero(imu([0.0, 0.0]))
    assert not gyro_reads_zero(imu([0.0, 1e-9]))
    assert not gyro_reads_zero(imu([]))


def test_missing_sensors_are_named_with_the_drive() -> None:
    with pytest.raises(SourceError, match=r"drive-7: gnss stream has no fix"):
        check_sensors(imu([0.0]), None, drive_id="drive-7")
    fix = Stream("gnss", np.zeros(2, np.int64), np.zeros((2, 3)), GNSS_COLUMNS)
    with pytest.raises(SourceError, match=r"drive-7: imu stream is empty"):
        check_sensors(None, fix, drive_id="drive-7")


def test_the_summary_has_truth_errors_only_with_truth() -> None:
    result = EkfResult(
        corrected=np.zeros((2, 4)),
        predicted=np.zeros((2, 4)),
        origin_lla=(1.0, 2.0, 3.0),
        fixes_used=5,
        gnss_gaps=1,
        longest_gnss_gap_s=2.5,
        fix_residual_rms_m=0.3,
    )
    plain = summarise(result, result.corrected, None)
    assert (plain.position_rmse_m, plain.speed_rmse_mps, plain.truth_frames) == (None, None, 0)
    assert (plain.origin_lat_deg, plain.origin_lon_deg, plain.origin_alt_m) == (1.0, 2.0, 3.0)
    truth = np.array([[3.0, 4.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]])
    scored = summarise(result, result.corrected, truth)
    assert scored.position_rmse_m == pytest.approx(np.sqrt(12.5))
    assert scored.speed_rmse_mps == pytest.approx(1.0)
    assert scored.truth_frames == 2
