import numpy as np
import pytest

from karnet_data.errors import ConfigError
from karnet_data.stages.actions import ActionConfig, class_table, discretise


def test_classes_follow_three_times_steering_plus_accel() -> None:
    steering = np.array([-0.3, -0.3, -0.3, 0.0, 0.0, 0.0, 0.25, 0.25, 0.25])
    accel = np.array([-4.0, 0.0, 2.0] * 3)
    assert discretise(steering, accel, ActionConfig()).tolist() == list(range(9))


def test_exact_zero_steering_is_straight_not_full_left() -> None:
    assert discretise(np.array([0.0]), np.array([0.0]), ActionConfig()).tolist() == [4]


def test_default_thresholds_are_midpoints_and_configurable() -> None:
    assert ActionConfig().thresholds("steering") == (-0.1, 0.1)
    assert ActionConfig().thresholds("accel") == (-1.5, 1.5)
    config = ActionConfig(accel_thresholds_mps2=(-0.5, 0.5))
    assert discretise(np.array([0.0, 0.0]), np.array([-0.6, 0.6]), config).tolist() == [3, 5]


def test_nan_is_refused_never_labelled() -> None:
    with pytest.raises(ValueError, match="NaN"):
        discretise(np.array([np.nan]), np.array([0.0]), ActionConfig())


def test_thresholds_must_be_ordered() -> None:
    with pytest.raises(ConfigError, match="low < high"):
        ActionConfig(steering_thresholds_rad=(0.1, -0.1))


def test_class_table_names_every_class() -> None:
    table = class_table()
    assert [row["class"] for row in table] == list(range(9))
    assert table[0]["label"] == "right+brake" and table[8]["label"] == "left+accelerate"
