"""Offline error-state EKF over one drive: the IMU predicts, GNSS position (and speed) corrects.

config     EkfConfig, validated once
rotations  quaternion and rotation helpers
filter     the pure propagate / predict / update functions, equations in their docstrings
checks     what the filter needs of its inputs; GNSS gaps and a zero gyro, the one definition
initial    the first state, from a chord between two fixes
online     OnlineEkf: the filter one sample at a time (the only implementation)
result     EkfResult: a drive's per-frame states (`stages.observe.run_ekf` feeds a recorded drive to
           OnlineEkf in event order)
summary    EkfSummary: one episode's EKF figures for the meta files
"""

from karnet_data.stages.ekf.checks import check_inputs, check_sensors, gnss_gaps, gyro_reads_zero
from karnet_data.stages.ekf.config import NS_PER_S, EkfConfig
from karnet_data.stages.ekf.filter import (
    ERROR_DIM,
    GRAVITY_Z_MPS2,
    H_POSITION,
    MIN_SPEED_UPDATE_MPS,
    NOMINAL_DIM,
    predict,
    propagate,
    replace_attitude,
    update,
    update_speed,
)
from karnet_data.stages.ekf.initial import Initial, gnss_covariance, imu_quaternions, initialise
from karnet_data.stages.ekf.online import OUTPUT_INDEX, OnlineEkf
from karnet_data.stages.ekf.result import EkfResult, log_summary
from karnet_data.stages.ekf.rotations import quat_exp, quat_from_yaw, quat_mul, quat_to_rot, skew
from karnet_data.stages.ekf.summary import EkfSummary, summarise

__all__ = [
    "ERROR_DIM",
    "GRAVITY_Z_MPS2",
    "H_POSITION",
    "MIN_SPEED_UPDATE_MPS",
    "NOMINAL_DIM",
    "NS_PER_S",
    "OUTPUT_INDEX",
    "EkfConfig",
    "EkfResult",
    "EkfSummary",
    "Initial",
    "OnlineEkf",
    "check_inputs",
    "check_sensors",
    "gnss_covariance",
    "gnss_gaps",
    "gyro_reads_zero",
    "imu_quaternions",
    "initialise",
    "log_summary",
    "predict",
    "propagate",
    "quat_exp",
    "quat_from_yaw",
    "quat_mul",
    "quat_to_rot",
    "replace_attitude",
    "skew",
    "summarise",
    "update",
    "update_speed",
]
