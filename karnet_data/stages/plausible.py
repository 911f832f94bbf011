"""Physically plausible GNSS fixes, checked where the fixes enter a drive (before alignment and the EKF).

A fix outside latitude [-90, 90] or longitude [-180, 180], with a non-finite value, or an altitude
outside [MIN_ALT_M, MAX_ALT_M] is no position on a road; a fix the car could only reach by moving
faster than MAX_SPEED_MPS (plus JUMP_ALLOWANCE_M of receiver noise) from the fix kept before it is a
glitch. Both are dropped and counted (`gnss_out_of_range_dropped`, `gnss_jump_dropped`: info.json's
repairs, the data card, the ingest line), never handed to the EKF: a fix at latitude 1e9 once drove
its state to 4e16 m and a 631 km fix residual, reported as a success.

Jumps are judged from an anchor that a glitch cannot be: the fix nearest the drive's median position
(sound while fewer than half the fixes are glitches), walking forward and backward in time from it and
keeping each fix reachable from the last one kept, so a bad first fix cannot condemn the good ones.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from karnet_data.records import FloatArray, Int64Array, Stream

MAX_SPEED_MPS = 100.0  # 360 km/h: no road car is faster between two fixes
JUMP_ALLOWANCE_M = 25.0  # receiver noise (several sigma of a consumer fix) on top of that distance
MIN_ALT_M, MAX_ALT_M = -1_000.0, 10_000.0  # below the Dead Sea shore, above any road
EARTH_RADIUS_M = 6_371_008.8  # mean radius: jumps are judged, not surveyed
OUT_OF_RANGE, JUMP = "gnss_out_of_range_dropped", "gnss_jump_dropped"
COUNTS = {
    OUT_OF_RANGE: "GNSS fix(es) outside latitude [-90, 90], longitude [-180, 180] or altitude "
    f"[{MIN_ALT_M:g}, {MAX_ALT_M:g}] m",
    JUMP: f"GNSS fix(es) faster than {MAX_SPEED_MPS:g} m/s from the fix before",
}


def plausible_fixes(gnss: Stream) -> tuple[Stream, dict[str, int]]:
    """`gnss` (columns lat_deg, lon_deg, alt_m; in time order) without its implausible fixes, and how
    many were dropped for each reason (only the reasons that dropped any)."""
    lat, lon, alt = (gnss.column(c) for c in ("lat_deg", "lon_deg", "alt_m"))
    in_range = (
        np.isfinite(lat) & np.isfinite(lon) & np.isfinite(alt)
        & (np.abs(lat) <= 90.0) & (np.abs(lon) <= 180.0) & (alt >= MIN_ALT_M) & (alt <= MAX_ALT_M)
    )  # fmt: skip
    candidates = np.flatnonzero(in_range)
    reachable = _reachable(gnss.t_ns[candidates], lat[candidates], lon[candidates])
    keep = np.zeros(len(gnss), bool)
    keep[candidates[reachable]] = True
    counts = {OUT_OF_RANGE: int(np.count_nonzero(~in_range)), JUMP: int(np.count_nonzero(~reachable))}
    kept = Stream(gnss.name, gnss.t_ns[keep], gnss.values[keep], gnss.columns, gnss.stamp_source)
    return kept, {k: v for k, v in counts.items() if v}


def describe(counts: dict[str, int]) -> str:
    """The plausibility drops among `counts`, in words ("" when there are none)."""
    return ", ".join(f"{counts[key]} {text}" for key, text in COUNTS.items() if counts.get(key))


def _reachable(t_ns: Int64Array, lat: FloatArray, lon: FloatArray) -> npt.NDArray[np.bool_]:
    """Which fixes (in range, in time order) a car could drive between, from the median anchor."""
    keep = np.zeros(len(t_ns), bool)
    if not len(t_ns):
        return keep
    anchor = _anchor(lat, lon)
    keep[anchor] = True
    for order in (range(anchor + 1, len(t_ns)), range(anchor - 1, -1, -1)):
        last = anchor
        for i in order:
            dt_s = abs(int(t_ns[i]) - int(t_ns[last])) / 1e9
            if _distance_m(lat[last], lon[last], lat[i], lon[i]) <= MAX_SPEED_MPS * dt_s + JUMP_ALLOWANCE_M:
                keep[i] = True
                last = i
    return keep


def _anchor(lat: FloatArray, lon: FloatArray) -> int:
    """The fix nearest the median latitude and longitude."""
    mid_lat, mid_lon = float(np.median(lat)), float(np.median(lon))
    east = (lon - mid_lon) * math.cos(math.radians(mid_lat))
    return int(np.argmin(east * east + (lat - mid_lat) ** 2))


def _distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Great-circle distance (haversine)."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    h = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * math.asin(min(1.0, math.sqrt(h)))
