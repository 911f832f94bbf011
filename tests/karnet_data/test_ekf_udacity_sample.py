"""ekf on real data: the Udacity CH03_002 sample (`../shared/fixtures/real/`, skipped when absent).

What the data turned out to be (each fact is checked below):
- 4,401 rows at 20 Hz on the camera clock. The GNSS fix changes in every row (so 4,401 fixes, not
  1 Hz), stored as float32: steps of about 0.42 m north and 0.67 m east. `twist.linear.*` (GNSS
  velocity) changes about once a second.
- The IMU's angular velocity is identically zero, so the attitude comes from its orientation
  quaternion, and that quaternion rotates ENU into the body (its conjugate is body-to-ENU): its
  heading then follows the GNSS course with no offset. The accelerometer is body x forward, y
  left, z up (REP-103) with the gravity reaction on +z.
- `twist.linear` is (north, east), NED's horizontal axes: v_east = +y, v_north = +x. That is an axis
  swap, not a pure 90° rotation (which would flip one sign and anti-correlate).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pandas as pd
import pytest

from karnet_data.records import (
    GNSS_COLUMNS,
    IMU_COLUMNS,
    IMU_ORIENTATION_COLUMNS,
    FloatArray,
    Int64Array,
    Stream,
)
from karnet_data.stages.ekf import EkfConfig, EkfResult, imu_quaternions, quat_to_rot
from karnet_data.stages.geo import geodetic_to_enu
from karnet_data.stages.observe import run_ekf

SAMPLE_NAME = "udacity_ch03_002_sample.csv"
# The config that fits this sample: orientation from the message (ENU-to-body), and the noise of its
# 20 Hz accelerometer (sample-to-sample std about 0.5 m/s² horizontally, 2.2 m/s² vertically).
UDACITY_SAMPLE_CONFIG = EkfConfig(
    attitude="imu_orientation", orientation_frame="enu_to_body", accel_noise_mps2=1.0
)
FIX_EVERY_1HZ = 20  # keep every 20th fix: the 1 Hz GNSS of a real MKZ


def time_to_ns(text: str) -> int:
    """'1479424215.8857028' -> int ns, exactly (float64 seconds lose ~0.2 µs at this epoch)."""
    sec, _, frac = text.strip().partition(".")
    return int(sec) * 1_000_000_000 + int((frac + "000000000")[:9])


@dataclass(frozen=True)
class UdacitySample:
    imu: Stream  # IMU_COLUMNS + IMU_ORIENTATION_COLUMNS, every row
    gnss: Stream  # the rows where the fix changes
    frame_t_ns: Int64Array  # every row: the camera clock
    fixes_lla: FloatArray  # (N, 3) the fix of every row
    gnss_velocity_en: FloatArray  # (N, 2) [east, north] = (twist.linear.y, twist.linear.x)
    gnss_velocity_fresh: npt.NDArray[np.bool_]  # (N,) rows where the GNSS velocity changed


def load_sample(path: Path) -> UdacitySample:
    """Streams in karnet's conventions from the merged CSV."""
    table = pd.read_csv(path, dtype={"Time": str})
    t_ns = np.array([time_to_ns(s) for s in table["Time"]], dtype=np.int64)
    imu_values = table[
        [f"linear_acceleration.{a}" for a in "xyz"]
        + [f"angular_velocity.{a}" for a in "xyz"]
        + [f"orientation.{a}" for a in "xyzw"]
    ].to_numpy(np.float64)
    lla = table[["latitude", "longitude", "altitude"]].to_numpy(np.float64)
    changed = np.r_[True, np.any(np.diff(lla, axis=0) != 0.0, axis=1)]
    twist = table[["twist.linear.y", "twist.linear.x"]].to_numpy(np.float64)
    fresh = np.r_[True, np.any(np.diff(twist, axis=0) != 0.0, axis=1)]
    return UdacitySample(
        imu=Stream("imu", t_ns, imu_values, IMU_COLUMNS + IMU_ORIENTATION_COLUMNS),
        gnss=Stream("gnss", t_ns[changed], lla[changed], GNSS_COLUMNS),
        frame_t_ns=t_ns,
        fixes_lla=lla,
        gnss_velocity_en=twist,
        gnss_velocity_fresh=fresh,
    )


@dataclass(frozen=True)
class SampleFigures:
    fixes_used: int
    frames_before_init: int
    fix_residual_rms_m: float  # after each update, at the fixes the filter used
    fix_distance_rms_m: float  # corrected vs every row's fix, used or held out
    fix_distance_max_m: float
    velocity_rms_mps: float  # corrected vs GNSS velocity where it is fresh (about 1 Hz)
    velocity_corr_east: float
    velocity_corr_north: float


def sample_figures(sample: UdacitySample, config: EkfConfig, fix_every: int = 1) -> SampleFigures:
    gnss = Stream("gnss", sample.gnss.t_ns[::fix_every], sample.gnss.values[::fix_every], GNSS_COLUMNS)
    result = run_ekf(sample.imu, gnss, sample.frame_t_ns, config)
    return figures_of(sample, result)


def figures_of(sample: UdacitySample, result: EkfResult) -> SampleFigures:
    ok = ~np.isnan(result.corrected[:, 0])
    lla = sample.fixes_lla
    fixes = geodetic_to_enu(lla[:, 0], lla[:, 1], lla[:, 2], result.origin_lla)
    distance = np.hypot(*(result.corrected[ok, :2] - fixes[ok, :2]).T)
    fresh = sample.gnss_velocity_fresh & ok
    v_ekf, v_gnss = result.corrected[fresh, 2:], sample.gnss_velocity_en[fresh]
    return SampleFigures(
        fixes_used=result.fixes_used,
        frames_before_init=int((~ok).sum()),
        fix_residual_rms_m=result.fix_residual_rms_m,
        fix_distance_rms_m=float(np.sqrt(np.mean(distance**2))),
        fix_distance_max_m=float(distance.max()),
        velocity_rms_mps=float(np.sqrt(np.mean(np.sum((v_ekf - v_gnss) ** 2, axis=1)))),
        velocity_corr_east=float(np.corrcoef(v_ekf[:, 0], v_gnss[:, 0])[0, 1]),
        velocity_corr_north=float(np.corrcoef(v_ekf[:, 1], v_gnss[:, 1])[0, 1]),
    )


def course_and_heading_deg(sample: UdacitySample) -> tuple[FloatArray, FloatArray]:
    """GNSS course (1 s chords, ENU, from east) and the heading of the message orientation's
    conjugate at the chords' midpoints, both in degrees."""
    lla = sample.fixes_lla
    enu = geodetic_to_enu(lla[:, 0], lla[:, 1], lla[:, 2], tuple(lla[0]))
    course = np.degrees(np.arctan2(enu[20:, 1] - enu[:-20, 1], enu[20:, 0] - enu[:-20, 0]))
    x, y, z, w = sample.imu.values[10:-10, 6:10].T
    x, y, z = -x, -y, -z  # conjugate
    heading = np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
    return course, heading


@functools.cache
def _cached_sample(path: Path) -> UdacitySample:
    return load_sample(path)


@pytest.fixture
def sample(real_fixtures: Path) -> UdacitySample:
    return _cached_sample(real_fixtures / SAMPLE_NAME)  # parsed once per session


def test_sample_layout(sample: UdacitySample) -> None:
    assert len(sample.frame_t_ns) == 4401
    assert len(sample.gnss) == 4401  # the fix changes in every row
    assert int(sample.gnss_velocity_fresh.sum()) == 221  # GNSS velocity: about 1 Hz
    assert not sample.imu.values[:, 3:6].any()  # no gyro
    dt_ms = np.diff(sample.frame_t_ns) / 1e6
    assert np.median(dt_ms) == pytest.approx(50.0, abs=0.5) and dt_ms.max() < 60.0
    steps_deg = np.abs(np.diff(sample.fixes_lla[:, :2], axis=0))
    lat_ulp, lon_ulp = np.spacing(np.float32(37.5)), np.spacing(np.float32(-122.3))
    assert np.allclose(steps_deg[:, 0] / lat_ulp, np.round(steps_deg[:, 0] / lat_ulp), atol=1e-3)
    assert np.allclose(steps_deg[:, 1] / lon_ulp, np.round(steps_deg[:, 1] / lon_ulp), atol=1e-3)


def test_orientation_quaternion_is_enu_to_body(sample: UdacitySample) -> None:
    course, heading = course_and_heading_deg(sample)
    offset = (course - heading + 180.0) % 360.0 - 180.0
    mean = math.degrees(np.angle(np.mean(np.exp(1j * np.radians(offset)))))
    assert mean == pytest.approx(0.06, abs=0.05)  # no yaw offset
    assert np.std(offset - mean) == pytest.approx(1.19, abs=0.1)
    assert np.ptp(np.unwrap(np.radians(heading))) > math.radians(150)  # and the car turns a lot


def test_gnss_velocity_axes_are_north_east(sample: UdacitySample) -> None:
    lla = sample.fixes_lla
    enu = geodetic_to_enu(lla[:, 0], lla[:, 1], lla[:, 2], tuple(lla[0]))
    t_s = (sample.frame_t_ns - sample.frame_t_ns[0]) / 1e9
    v_fix = (enu[20:, :2] - enu[:-20, :2]) / (t_s[20:] - t_s[:-20])[:, None]  # 1 s chords
    twist_y, twist_x = sample.gnss_velocity_en[10:-10].T
    assert np.corrcoef(v_fix[:, 0], twist_y)[0, 1] > 0.998  # v_east = +twist.linear.y
    assert np.corrcoef(v_fix[:, 1], twist_x)[0, 1] > 0.998  # v_north = +twist.linear.x
    assert np.corrcoef(v_fix[:, 1], -twist_x)[0, 1] < -0.998  # a 90° rotation would flip one


def test_ekf_stays_within_a_metre_of_every_fix(sample: UdacitySample) -> None:
    fig = sample_figures(sample, UDACITY_SAMPLE_CONFIG)
    assert fig.fixes_used == 4391 and fig.frames_before_init == 11  # the 0.5 s chord
    assert fig.fix_residual_rms_m == pytest.approx(0.264, abs=0.02)
    assert fig.fix_distance_rms_m == pytest.approx(0.264, abs=0.02)  # frames are the fix rows
    assert fig.fix_distance_max_m == pytest.approx(0.84, abs=0.05)
    assert fig.velocity_rms_mps == pytest.approx(0.344, abs=0.02)
    assert min(fig.velocity_corr_east, fig.velocity_corr_north) > 0.999


def test_ekf_with_1hz_fixes_tracks_the_held_out_fixes(sample: UdacitySample) -> None:
    """Every 20th fix in, all 4,401 compared: the IMU carries the state between fixes."""
    fig = sample_figures(sample, UDACITY_SAMPLE_CONFIG, fix_every=FIX_EVERY_1HZ)
    assert fig.fixes_used == 221
    assert fig.fix_residual_rms_m == pytest.approx(0.347, abs=0.03)
    assert fig.fix_distance_rms_m == pytest.approx(0.519, abs=0.03)  # the published code: ~26 m
    assert fig.fix_distance_max_m == pytest.approx(1.93, abs=0.1)
    assert fig.velocity_rms_mps == pytest.approx(0.406, abs=0.03)
    assert min(fig.velocity_corr_east, fig.velocity_corr_north) > 0.999


@pytest.mark.parametrize(
    ("frame", "yaw_offset_rad", "distance_rms_m"),
    [("body_to_enu", 0.0, 4.35), ("enu_to_body", math.pi / 2, 4.72)],
)
def test_a_wrong_orientation_convention_puts_the_filter_metres_off(
    sample: UdacitySample, frame: str, yaw_offset_rad: float, distance_rms_m: float
) -> None:
    wrong = EkfConfig(
        attitude="imu_orientation",
        orientation_frame=frame,  # type: ignore[arg-type]
        orientation_yaw_offset_rad=yaw_offset_rad,
        accel_noise_mps2=1.0,
    )
    fig = sample_figures(sample, wrong, fix_every=FIX_EVERY_1HZ)
    assert fig.fix_distance_rms_m == pytest.approx(distance_rms_m, abs=0.2)


def test_the_accelerometer_is_rep103_and_carries_the_state_between_fixes(
    sample: UdacitySample,
) -> None:
    """Turning its axes by 180° about z, or dropping it (gravity reaction only), costs metres."""

    def with_accel(f: FloatArray) -> UdacitySample:
        values = sample.imu.values.copy()
        values[:, 0:3] = f
        return dataclasses.replace(sample, imu=dataclasses.replace(sample.imu, values=values))

    f = sample.imu.values[:, 0:3]
    turned = with_accel(f * np.array([-1.0, -1.0, 1.0]))
    q = imu_quaternions(sample.imu, UDACITY_SAMPLE_CONFIG)
    gravity_only = with_accel(np.array([quat_to_rot(row)[2] * 9.80665 for row in q]))  # Rᵀ (-g)
    fig = sample_figures(turned, UDACITY_SAMPLE_CONFIG, fix_every=FIX_EVERY_1HZ)
    assert fig.fix_distance_rms_m == pytest.approx(5.07, abs=0.2)
    fig = sample_figures(gravity_only, UDACITY_SAMPLE_CONFIG, fix_every=FIX_EVERY_1HZ)
    assert fig.fix_distance_rms_m == pytest.approx(3.35, abs=0.2)
