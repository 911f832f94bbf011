"""The online filter is the offline one: a drive fed one sample at a time gives run_ekf's states."""

from __future__ import annotations

import numpy as np
import pytest

from karnet_data.records import SPEED_COLUMNS, Stream
from karnet_data.stages.ekf import EkfConfig
from karnet_data.stages.ekf.online import OnlineEkf
from karnet_data.stages.observe import run_ekf
from tests.karnet_data.test_ekf import synthetic_drive


def _feed_online(
    imu: Stream, gnss: Stream, speed: Stream, frame_t_ns: np.ndarray, config: EkfConfig
) -> np.ndarray:
    """Replay the streams through the raw API (lla fixes, raw IMU rows) in time order."""
    events = [(int(t), 0, k) for k, t in enumerate(imu.t_ns)]
    events += [(int(t), 1, k) for k, t in enumerate(gnss.t_ns)]
    events += [(int(t), 2, k) for k, t in enumerate(speed.t_ns)]
    events += [(int(t), 3, k) for k, t in enumerate(frame_t_ns)]
    out = np.full((len(frame_t_ns), 8), np.nan)
    ekf = OnlineEkf(config)
    dt_s = np.append(np.diff(frame_t_ns), np.median(np.diff(frame_t_ns))) / 1e9
    for t, kind, k in sorted(events):
        if kind == 0:
            ekf.imu(t, imu.values[k])
        elif kind == 1:
            ekf.gnss(t, tuple(gnss.values[k]))
        elif kind == 2:
            ekf.speed(t, float(speed.values[k, 0]))
        else:
            state = ekf.state_at(t, float(dt_s[k]))
            if state is not None:
                out[k] = np.concatenate(state)
    return out


@pytest.mark.parametrize("attitude", ["gyro", "imu_orientation"])
def test_a_drive_fed_one_sample_at_a_time_equals_the_offline_filter(attitude: str) -> None:
    drive = synthetic_drive(duration_s=20.0)
    speed_t = drive.imu.t_ns[::2]
    speed = Stream("speed", speed_t, np.full((len(speed_t), 1), 5.0), SPEED_COLUMNS)
    config = EkfConfig(attitude=attitude, speed_sigma_mps=0.5)  # type: ignore[arg-type]
    offline = run_ekf(drive.imu, drive.gnss, drive.frame_t_ns, config, speed=speed)
    online = _feed_online(drive.imu, drive.gnss, speed, drive.frame_t_ns, config)
    expected = np.hstack([offline.corrected, offline.predicted])
    assert np.array_equal(np.isnan(online), np.isnan(expected))
    assert np.isnan(expected[:, 0]).sum() > 0  # frames before the start: NaN both ways
    np.testing.assert_allclose(online, expected, rtol=0, atol=1e-9)


def test_the_online_filter_reports_no_state_before_it_starts() -> None:
    ekf = OnlineEkf(EkfConfig())
    ekf.imu(0, np.array([0.0, 0.0, 9.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
    assert ekf.state_at(0) is None and not ekf.started
