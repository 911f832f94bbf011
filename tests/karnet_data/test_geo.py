"""geo: the pymap3d wrappers keep shapes and agree with the WGS84 radii of curvature."""

from __future__ import annotations

import math

import numpy as np
import pytest

from karnet_data.stages.geo import enu_to_geodetic, geodetic_to_enu

ORIGIN = (37.545265, -122.326492, 8.13)  # the Udacity CH03_002 sample's first fix
WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3


def test_origin_maps_to_zero() -> None:
    enu = geodetic_to_enu(ORIGIN[0], ORIGIN[1], ORIGIN[2], ORIGIN)
    assert enu.shape == (1, 3)
    np.testing.assert_allclose(enu, 0.0, atol=1e-9)


def test_small_steps_match_the_wgs84_radii_of_curvature() -> None:
    lat = math.radians(ORIGIN[0])
    w = 1.0 - WGS84_E2 * math.sin(lat) ** 2
    meridian_m = WGS84_A_M * (1.0 - WGS84_E2) / w**1.5  # north-south radius
    normal_m = WGS84_A_M / math.sqrt(w)  # east-west radius, times cos(lat) on the parallel
    step_deg = 1e-4
    enu = geodetic_to_enu(
        np.array([ORIGIN[0] + step_deg, ORIGIN[0]]),
        np.array([ORIGIN[1], ORIGIN[1] + step_deg]),
        np.array([ORIGIN[2], ORIGIN[2]]),
        ORIGIN,
    )
    step_rad = math.radians(step_deg)
    assert enu[0, 1] == pytest.approx(meridian_m * step_rad, abs=2e-4)  # about 11.1 m north
    assert enu[1, 0] == pytest.approx(normal_m * math.cos(lat) * step_rad, abs=2e-4)
    assert abs(enu[0, 0]) < 1e-6 and abs(enu[1, 1]) < 1e-3


def test_round_trip_is_exact_to_a_micrometre() -> None:
    rng = np.random.default_rng(0)
    enu = rng.uniform(-5000.0, 5000.0, size=(200, 3)) * np.array([1.0, 1.0, 0.02])
    lla = enu_to_geodetic(enu, ORIGIN)
    assert lla.shape == (200, 3) and lla.dtype == np.float64
    back = geodetic_to_enu(lla[:, 0], lla[:, 1], lla[:, 2], ORIGIN)
    np.testing.assert_allclose(back, enu, atol=1e-6)


def test_shape_mismatch_is_an_error() -> None:
    with pytest.raises(ValueError, match=r"three \(N,\) columns"):
        geodetic_to_enu(np.zeros(3), np.zeros(2), np.zeros(3), ORIGIN)
    with pytest.raises(ValueError, match=r"\(N, 3\) array"):
        enu_to_geodetic(np.zeros((4, 2)), ORIGIN)
