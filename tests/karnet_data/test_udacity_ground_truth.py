"""A Udacity-shaped bag with a known trajectory, through the whole pipeline: rows, classes, EKF error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from karnet_data.build.pipeline import build_dataset
from karnet_data.format.dataset import open_dataset
from karnet_data.sources.rosbag.udacity import UdacitySource
from karnet_data.stages import geo
from karnet_data.stages.actions import ActionConfig, discretise
from karnet_data.stages.recipe import IngestConfig
from tests.karnet_data import bag_factory as bf

DURATION_S = 40.0
# Measured on this bag (40 s, GNSS sigma 1 m at 1 Hz, speed from the steering report): the raw fixes'
# own 2-D error is 1.41 m.
POSITION_RMSE_M = 1.038
SPEED_RMSE_MPS = 0.0035


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, bf.Written]:
    root = tmp_path_factory.mktemp("truth")
    written = bf.write_drive(
        root / "drive", bf.BagSpec(duration_s=DURATION_S, gnss_sigma_m=1.0, extras=False)
    )
    out = root / "ds"
    build_dataset(UdacitySource([root / "drive"]), IngestConfig(), out)
    return out, written


def frames(out: Path) -> dict[str, np.ndarray]:
    ds = open_dataset(out)  # one drive: its train, validation and test shards, in time order
    table = pa.concat_tables([pq.read_table(path) for path in ds.shard_paths()])
    return {
        "t_ns": np.asarray(table["t_ns"]),
        "class": np.asarray(table["action_class"]),
        "corrected": np.array(table["ekf_corrected"].to_pylist()),
    }


def truth_seconds(t_ns: np.ndarray) -> np.ndarray:
    return (t_ns - bf.START_NS) / 1e9


def test_nearly_every_camera_frame_becomes_a_row_keyed_by_its_header_stamp(
    built: tuple[Path, bf.Written],
) -> None:
    out, written = built
    rows = frames(out)["t_ns"]
    stamps = written.camera_t_ns["center"]
    assert set(rows) <= set(stamps.tolist())
    assert len(rows) >= 0.95 * len(stamps)  # the EKF needs two fixes (about 1 s) before its first row


def test_frames_in_steady_segments_get_the_true_class(built: tuple[Path, bf.Written]) -> None:
    out, _ = built
    rows = frames(out)
    t = truth_seconds(rows["t_ns"])
    steering, accel = bf.TRAJECTORY.steering_rad(t), bf.TRAJECTORY.accel_mps2(t)
    true = discretise(steering, accel, ActionConfig())
    # Steady: away from the bin thresholds (+-0.1 rad, +-1.5 m/s²), where a 50 ms lag cannot flip a bin.
    steady = (np.abs(np.abs(steering) - 0.1) > 0.02) & (np.abs(np.abs(accel) - 1.5) > 0.3)
    agreement = np.mean(rows["class"][steady] == true[steady])
    assert steady.sum() > 400 and agreement >= 0.9, agreement
    assert len(set(true[steady].tolist())) >= 6  # the drive visits most classes


def test_ekf_error_against_the_known_trajectory_with_1_hz_gnss(built: tuple[Path, bf.Written]) -> None:
    out, _ = built
    rows = frames(out)
    episode = open_dataset(out).episodes().to_pylist()[0]
    origin = (episode["ekf_origin_lat_deg"], episode["ekf_origin_lon_deg"], episode["ekf_origin_alt_m"])
    t = truth_seconds(rows["t_ns"])
    east, north, _ = bf.TRAJECTORY.pose(t)
    lat_lon = np.array([bf.enu_to_latlon(float(e), float(n)) for e, n in zip(east, north, strict=True)])
    truth = geo.geodetic_to_enu(lat_lon[:, 0], lat_lon[:, 1], np.full(len(t), bf.ALT0_M), origin)
    est = rows["corrected"]
    position_rmse = np.sqrt(np.mean(np.sum((est[:, :2] - truth[:, :2]) ** 2, axis=1)))
    speed_rmse = np.sqrt(np.mean((np.linalg.norm(est[:, 2:], axis=1) - bf.TRAJECTORY.speed_mps(t)) ** 2))
    assert position_rmse < 2.0 and speed_rmse < 0.7
    assert position_rmse == pytest.approx(POSITION_RMSE_M, abs=0.15)
    assert speed_rmse == pytest.approx(SPEED_RMSE_MPS, abs=0.003)
