"""Geodetic <-> local east-north-up, as thin vectorised wrappers over pymap3d (WGS84).

The EKF works in an ENU frame whose origin is a drive's first GNSS fix. pymap3d does the geodesy; this
module only fixes the array shapes: (N,) columns in, (N, 3) tables out, float64 throughout.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pymap3d

from karnet_data.records import FloatArray

Origin = tuple[float, float, float]  # (lat_deg, lon_deg, alt_m)


def geodetic_to_enu(
    lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike, alt_m: npt.ArrayLike, origin: Origin
) -> FloatArray:
    """(N, 3) [east_m, north_m, up_m] of N geodetic points in the ENU frame at `origin`."""
    lat, lon, alt = _columns(lat_deg, lon_deg, alt_m)
    east, north, up = pymap3d.geodetic2enu(lat, lon, alt, *origin, deg=True)
    return np.column_stack([east, north, up]).astype(np.float64, copy=False)  # (N, 3)


def enu_to_geodetic(enu_m: npt.ArrayLike, origin: Origin) -> FloatArray:
    """(N, 3) [lat_deg, lon_deg, alt_m] of N ENU points (N, 3) in the frame at `origin`."""
    enu = np.asarray(enu_m, dtype=np.float64)
    if enu.ndim != 2 or enu.shape[1] != 3:
        raise ValueError(f"enu_to_geodetic expects an (N, 3) array, got shape {enu.shape}")
    lat, lon, alt = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2], *origin, deg=True)
    return np.column_stack([lat, lon, alt]).astype(np.float64, copy=False)  # (N, 3)


def _columns(
    lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike, alt_m: npt.ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    lat, lon, alt = (np.atleast_1d(np.asarray(a, dtype=np.float64)) for a in (lat_deg, lon_deg, alt_m))
    if lat.ndim != 1 or lat.shape != lon.shape or lat.shape != alt.shape:
        raise ValueError(
            f"geodetic_to_enu expects three (N,) columns, got {lat.shape}, {lon.shape}, {alt.shape}"
        )
    return lat, lon, alt
