"""The speed-report update of the EKF, and the EKF against the simulator's truth on the default recipe."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from karnet_data.build.pipeline import build_dataset
from karnet_data.errors import ConfigError
from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource, highway_ingest_config
from karnet_data.stages.ekf import ERROR_DIM, EkfConfig, update_speed


def state(vx: float, vy: float) -> np.ndarray:
    return np.array([0.0, 0.0, 0.0, vx, vy, 0.0, 1.0, 0.0, 0.0, 0.0])


def test_speed_update_moves_velocity_along_its_direction_only() -> None:
    P = np.eye(ERROR_DIM)
    x, P_new = update_speed(state(3.0, 4.0), P, 6.0, 0.1)
    assert np.hypot(x[3], x[4]) == pytest.approx(6.0 - 1.0 * 0.01 / 1.01, rel=1e-9)  # K = P/(P+σ²)
    assert np.arctan2(x[4], x[3]) == pytest.approx(np.arctan2(4.0, 3.0))
    along = np.array([0.6, 0.8])
    assert along @ P_new[3:5, 3:5] @ along == pytest.approx(0.01 / 1.01)
    assert np.all(np.linalg.eigvalsh(P_new) > 0)


def test_speed_update_is_skipped_when_standing_still() -> None:
    x0, P0 = state(0.1, 0.0), np.eye(ERROR_DIM)
    x, P = update_speed(x0, P0, 3.0, 0.1)
    assert x is x0 and P is P0


def test_speed_sigma_must_be_positive() -> None:
    with pytest.raises(ConfigError, match="speed_sigma_mps must be > 0"):
        EkfConfig(speed_sigma_mps=0.0)


@pytest.mark.parametrize("speed_sigma", [0.1, None])
def test_ekf_against_the_simulators_truth_on_the_default_recipe(tmp_path, speed_sigma) -> None:  # type: ignore[no-untyped-def]
    """The default highway recipe (two of its episodes, shortened): position RMSE below the GNSS
    sigma (1 m) and speed RMSE below 0.5 m/s, with the speed report fused. Without it the filter is
    worse than the raw fixes (whose 2-D RMS error is 1.41 m): 1 Hz fixes observe the heading weakly."""
    recipe = highway_ingest_config()
    config = dataclasses.replace(recipe, ekf=dataclasses.replace(recipe.ekf, speed_sigma_mps=speed_sigma))
    result = build_dataset(HighwaySource(HighwayConfig(episodes=2, steps=200)), config, tmp_path / "hw")
    frames = sum(e.ekf.truth_frames for e in result.episodes)
    pos = np.sqrt(
        sum((e.ekf.position_rmse_m or 0) ** 2 * e.ekf.truth_frames for e in result.episodes) / frames
    )
    speed = np.sqrt(
        sum((e.ekf.speed_rmse_mps or 0) ** 2 * e.ekf.truth_frames for e in result.episodes) / frames
    )
    if speed_sigma is not None:
        assert pos == pytest.approx(0.646, abs=0.05) and pos < 1.0
        assert speed == pytest.approx(0.0095, abs=0.002)
    else:
        assert pos == pytest.approx(1.766, abs=0.05)
        assert speed == pytest.approx(0.893, abs=0.05)
