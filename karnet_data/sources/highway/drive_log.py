"""A recorded closed-loop drive in highway-env: what DAgger's rounds append to a dataset.

A drive log is one Parquet file per episode, one row per simulation step: the ego's state and the
control it executed (highway-env's axes, as `rollout._run` logs them), the expert's clean decision held
at that step and the side of the expert's target lane; at each camera step also the frame (PNG) and the
expert's plan from the state reached. Whoever drove (a policy, the expert, or a mix), the labels are the
expert's: the shadow expert of the closed loop, asked at every decision from the car's own state.

The file is a source file like a bag: a dataset records its name and sha256, and `karnet dataset
rebuild` reads it again (`dagger.py`), so a DAgger round's dataset rebuilds without its policy.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from karnet_data.errors import SourceError
from karnet_data.files import write_atomically
from karnet_data.records import FloatArray, ImageArray, Int64Array
from karnet_data.stages.targets import EXPERT_PLAN_COLUMNS

LOG_FORMAT = 1
STATE_COLUMNS = ("x_m", "y_m", "heading_rad", "speed_mps", "steering_rad", "accel_mps2", "beta_rad")
META_KEY = b"karnet.drive_log"


@dataclass(frozen=True)
class DriveLog:
    """One recorded episode (highway-env's axes: y down, steering positive right)."""

    seed: int
    state: FloatArray  # (steps, 7) STATE_COLUMNS: the executed control of each step
    decisions: FloatArray  # (steps, 2) the expert's held decision: steering, acceleration
    lane_change: Int64Array  # (steps,) lanes.lane_change_side of the expert's target lane
    frame_steps: Int64Array  # (frames,) the step of each frame
    frames: list[ImageArray]  # (frames,) grayscale
    plans: FloatArray  # (frames, len(EXPERT_PLAN_COLUMNS)) the expert's plan at each frame
    crashed: bool
    lineage: dict[str, Any] = field(default_factory=dict)  # who drove: policy, round, expert share


def write_drive_log(log: DriveLog, path: Path) -> None:
    """Write `log` to `path` (complete or not at all); the same log gives the same bytes."""
    steps = len(log.state)
    at = {int(k): i for i, k in enumerate(log.frame_steps)}
    images = [_png(log.frames[at[k]]) if k in at else None for k in range(steps)]
    plans = [log.plans[at[k]].tolist() if k in at else None for k in range(steps)]
    columns: dict[str, Any] = {name: log.state[:, i] for i, name in enumerate(STATE_COLUMNS)}
    columns |= {
        "decision_steering_rad": log.decisions[:, 0],
        "decision_accel_mps2": log.decisions[:, 1],
        "lane_change": log.lane_change.astype(np.int8),
        "image_png": pa.array(images, pa.binary()),
        "plan": pa.array(plans, pa.list_(pa.float64(), len(EXPERT_PLAN_COLUMNS))),
    }
    meta = {"format": LOG_FORMAT, "seed": log.seed, "crashed": log.crashed, "lineage": log.lineage}
    table = pa.table(columns).replace_schema_metadata({META_KEY: json.dumps(meta, sort_keys=True)})
    write_atomically(path, lambda tmp: pq.write_table(table, tmp, compression="zstd", write_statistics=False))


def read_drive_log(path: Path) -> DriveLog:
    """The log at `path`; a SourceError names the file when it is not one."""
    meta = read_log_meta(path)
    rows = pq.read_table(path).to_pydict()
    steps = np.flatnonzero([b is not None for b in rows["image_png"]]).astype(np.int64)
    return DriveLog(
        seed=int(meta["seed"]),
        state=np.column_stack([np.asarray(rows[c], np.float64) for c in STATE_COLUMNS]),
        decisions=np.column_stack(
            [np.asarray(rows["decision_steering_rad"], np.float64), np.asarray(rows["decision_accel_mps2"])]
        ),
        lane_change=np.asarray(rows["lane_change"], np.int64),
        frame_steps=steps,
        frames=[_unpng(rows["image_png"][k], path) for k in steps],
        plans=np.array([rows["plan"][k] for k in steps], np.float64).reshape(-1, len(EXPERT_PLAN_COLUMNS)),
        crashed=bool(meta["crashed"]),
        lineage=dict(meta.get("lineage", {})),
    )


def read_log_meta(path: Path) -> dict[str, Any]:
    """A drive log's seed, crashed flag and lineage, from its footer alone; a SourceError names the file
    when it is not a drive log of this format."""
    try:
        meta: dict[str, Any] = json.loads((pq.read_schema(path).metadata or {})[META_KEY])
    except (OSError, KeyError, ValueError, pa.ArrowException) as err:
        raise SourceError(
            f"{path}: not a karnet drive log ({err}); pass the files `karnet dagger` wrote"
        ) from None
    if meta.get("format") != LOG_FORMAT:
        raise SourceError(f"{path}: drive log format {meta.get('format')}, this karnet reads {LOG_FORMAT}")
    return meta


def _png(image: ImageArray) -> bytes:
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise SourceError("a drive log frame could not be encoded as PNG")
    return bytes(buf)


def _unpng(data: bytes, path: Path) -> ImageArray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise SourceError(f"{path}: a frame does not decode; the drive log is damaged, record it again")
    return np.asarray(image, np.uint8)
