"""Physical plausibility at the source (stages/plausible.py): GNSS fixes no car could report are dropped
and counted where they enter, never handed to the EKF; the counts reach info.json, the card and the
ingest line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_data.format.dataset import open_dataset
from karnet_data.records import GNSS_COLUMNS, Stream
from karnet_data.stages.plausible import JUMP, MAX_SPEED_MPS, OUT_OF_RANGE, plausible_fixes
from tests.karnet_data import bag_factory as bf

M_PER_DEG = 111_195.0  # one degree of latitude on the mean sphere


def fixes(lat: list[float], lon: list[float] | None = None, t_s: list[float] | None = None) -> Stream:
    n = len(lat)
    lon = lon if lon is not None else [-122.1] * n
    t = np.array(t_s if t_s is not None else range(n), np.float64)
    values = np.column_stack([lat, lon, [10.0] * n]).astype(np.float64)
    return Stream("gnss", (t * 1e9).astype(np.int64), values, GNSS_COLUMNS)


def north(metres: float) -> float:
    return 37.4 + metres / M_PER_DEG


@pytest.mark.parametrize(
    "bad",
    [(1e9, -122.1), (-90.5, -122.1), (37.4, 180.01), (37.4, -1e6), (math.nan, -122.1), (37.4, math.inf)],
)
def test_a_fix_off_the_globe_is_dropped_and_counted(bad: tuple[float, float]) -> None:
    lat = [north(10.0 * k) for k in range(5)]
    lon = [-122.1] * 5
    lat[2], lon[2] = bad
    kept, counts = plausible_fixes(fixes(lat, lon))
    assert counts == {OUT_OF_RANGE: 1} and len(kept) == 4
    assert 2 * 10**9 not in kept.t_ns.tolist()


def test_an_altitude_no_road_has_is_dropped() -> None:
    stream = fixes([north(0), north(10), north(20)])
    stream.values[1, 2] = 50_000.0
    assert plausible_fixes(stream)[1] == {OUT_OF_RANGE: 1}


def test_a_jump_faster_than_a_car_is_dropped_and_the_drive_goes_on() -> None:
    metres = [0.0, 20.0, 40.0, 5_000.0, 80.0, 100.0]  # 1 Hz at 20 m/s, one fix 5 km away
    kept, counts = plausible_fixes(fixes([north(m) for m in metres]))
    assert counts == {JUMP: 1} and kept.t_ns.tolist() == [t * 10**9 for t in (0, 1, 2, 4, 5)]


def test_a_bad_first_fix_does_not_condemn_the_good_ones() -> None:
    metres = [90_000.0, *(20.0 * k for k in range(1, 8))]  # the first fix 90 km off, in range
    kept, counts = plausible_fixes(fixes([north(m) for m in metres]))
    assert counts == {JUMP: 1} and len(kept) == 7 and kept.t_ns[0] == 10**9


def test_a_fast_car_with_noisy_fixes_and_a_gap_keeps_every_fix() -> None:
    rng = np.random.default_rng(0)
    t = [0.0, 0.1, 0.2, 0.3, 60.3, 60.4]  # 10 Hz, then a minute's gap in a tunnel
    metres = [0.9 * MAX_SPEED_MPS * s + rng.normal(0, 3.0) for s in t]
    kept, counts = plausible_fixes(fixes([north(m) for m in metres], t_s=t))
    assert counts == {} and len(kept) == len(t)


def test_no_fixes_and_one_fix_are_plausible() -> None:
    assert plausible_fixes(fixes([]))[1] == {}
    assert len(plausible_fixes(fixes([37.4]))[0]) == 1


def test_an_ingest_drops_a_fix_at_latitude_1e9_counts_it_and_the_ekf_stays_sane(tmp_path: Path) -> None:
    spec = bf.BagSpec(duration_s=4.0, extras=False, gnss_bad_fixes=((1, 1e9, -122.1), (2, 37.9, -122.1)))
    bag = bf.write_drive(tmp_path / "bags", spec).paths[0]  # fix 2: in range, 55 km off
    result = CliRunner().invoke(app, ["ingest", "udacity", str(bag), "--out", str(tmp_path / "ds")])
    assert result.exit_code == 0, result.output
    assert (
        "dropped:    1 GNSS fix(es) outside latitude [-90, 90], longitude [-180, 180] or altitude "
        "[-1000, 10000] m, 1 GNSS fix(es) faster than 100 m/s from the fix before (see meta/info.json repairs)"
    ) in result.stdout
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert (info["repairs"][OUT_OF_RANGE], info["repairs"][JUMP]) == (1, 1)
    assert info["ekf"]["fix_residual_rms_m"] < 50.0  # was 631 km with the fix kept
    assert f"| {OUT_OF_RANGE} | 1 |" in (tmp_path / "ds" / "README.md").read_text()
    assert open_dataset(tmp_path / "ds").info.repairs == info["repairs"]
