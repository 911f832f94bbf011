"""A tiny dataset folder in the pipeline's exact layout, written with pyarrow in milliseconds.

It keeps the model tests independent of the simulator: a few episodes of 256x256 grayscale PNG frames
(a bright bar that moves across a textured background, so consecutive frames are predictable), EKF
states that follow a straight drive (world frame, and the vehicle-frame `ego_*` columns), seeded action
classes, all three splits, one episode split into train and validation time
blocks (kept in one shard, under the folder of its first split), and one gap in `t_ns`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from karnet_data import FORMAT_VERSION
from karnet_data.format.images import image_value
from karnet_data.format.integrity import version_id_of
from karnet_data.format.metadata import EpisodeRow, Episodes, FileEntry, write_meta
from karnet_data.format.schema import (
    EGO_COLUMNS,
    EPISODES_PATH,
    FRAME_SCHEMA,
    GNSS_FIELDS,
    IMU_FIELDS,
    INFO_PATH,
    MANIFEST_PATH,
    PROVENANCE_PATH,
    SPLITS,
    STALENESS_FIELDS,
    STATS_COLUMNS,
    STATS_PATH,
    shard_path,
)
from karnet_data.records import sha256_file
from karnet_data.stages.actions import class_table
from karnet_data.stages.targets import driving_targets

FRAME_INTERVAL_NS = 50_000_000  # 20 Hz


@dataclass(frozen=True)
class EpisodeSpec:
    episode_id: str
    splits: tuple[tuple[str, int], ...]  # contiguous (split, frames) blocks in time order
    gap_after: int | None = None  # frame index after which t_ns jumps by 10 intervals
    action_class: int | None = None  # every frame's class (None: seeded, 0..8)

    @property
    def frames(self) -> int:
        return sum(n for _, n in self.splits)


DEFAULT_EPISODES = (
    EpisodeSpec("ep-000", (("train", 24),)),
    EpisodeSpec("ep-001", (("train", 16), ("validation", 8))),  # a long drive cut into time blocks
    EpisodeSpec("ep-002", (("train", 20),), gap_after=9),
    EpisodeSpec("ep-003", (("validation", 12),)),
    EpisodeSpec("ep-004", (("test", 16),)),
)


def frame_image(episode: int, k: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """A textured gradient with a bright vertical bar that moves 6 px per frame."""
    y, x = np.mgrid[0:size, 0:size]
    image = 40 + 60 * x / size + 30 * np.sin(y / (7 + episode))
    left = (20 + 6 * k + 37 * episode) % (size - 24)
    image[:, left : left + 24] = 220
    image[size // 2 + 20 : size // 2 + 40, :] = 90 + 10 * episode  # a "road marking" band
    image = image + rng.normal(0, 4, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def _episode_rows(
    index: int, spec: EpisodeSpec, size: int, seed: int, ego: bool, targets: bool = False,
    interval_ns: int = FRAME_INTERVAL_NS,
) -> dict[str, list[object]]:  # fmt: skip
    rng = np.random.default_rng([seed, index])
    n = spec.frames
    t = np.arange(n, dtype=np.int64) * interval_ns + 1_000_000_000 * (index + 1)
    if spec.gap_after is not None:
        t[spec.gap_after + 1 :] += 10 * interval_ns
    t_s = (t - t[0]) / 1e9
    speed = 10.0 + 2.0 * index
    east, north = speed * t_s, 0.5 * t_s
    corrected = np.stack([east, north, np.full(n, speed), np.full(n, 0.5)], axis=1)
    corrected += rng.normal(0, 0.1, corrected.shape)
    predicted = corrected + rng.normal(0, 0.05, corrected.shape)
    splits = [name for name, count in spec.splits for _ in range(count)]
    steering = rng.uniform(-0.3, 0.3, n)
    accel = rng.uniform(-4, 4, n)
    rows: dict[str, list[object]] = {
        "episode_id": [spec.episode_id] * n,
        "frame_index": list(range(n)),
        "t_ns": t.tolist(),
        "image": [
            image_value(cv2.imencode(".png", frame_image(index, k, size, rng))[1].tobytes()) for k in range(n)
        ],
        "steering_rad": steering.tolist(),
        "accel_mps2": accel.tolist(),
        "speed_mps": [speed] * n,
        # drawn either way, so the columns after it keep their values
        "action_class": _classes(rng.integers(0, 9, n), spec.action_class),
        "ekf_corrected": corrected.tolist(),
        "ekf_predicted": predicted.tolist(),
        "truth_state": corrected.tolist(),
        # the ego columns draw from their own stream, so the other columns keep their values
        **(_ego_rows(speed, n, np.random.default_rng([seed, index, 1])) if ego else {}),
        "split": splits,
    }
    if targets:  # the driving targets of the straight drive (stages.targets), null past its end
        found = driving_targets(t, corrected)
        for name, values in zip(
            ("waypoints", "speed_ahead_mps", "command"),
            zip(*(found.row(k).values() for k in range(n)), strict=True),
            strict=True,
        ):
            rows[name] = list(values)
    for name in IMU_FIELDS:
        rows[name] = rng.normal(0, 1, n).tolist()
    for name in GNSS_FIELDS:
        rows[name] = rng.normal(0, 1, n).tolist()
    for name in STALENESS_FIELDS:
        rows[name] = [0] * n
    return rows


def _classes(drawn: np.ndarray, fixed: int | None) -> list[int]:
    return drawn.tolist() if fixed is None else [fixed] * len(drawn)


def _ego_rows(speed: float, n: int, rng: np.random.Generator) -> dict[str, list[object]]:
    """[speed, a_long, a_lat, yaw rate]: a near-constant speed with noisy accelerations."""
    ego_c = np.stack(
        [np.full(n, speed), rng.normal(0, 0.5, n), rng.normal(0, 0.3, n), rng.normal(0, 0.05, n)], 1
    )
    ego_p = ego_c + rng.normal(0, 0.05, ego_c.shape)
    corrected, predicted = EGO_COLUMNS
    return {corrected: ego_c.tolist(), predicted: ego_p.tolist()}


def _frame_schema(ego: bool) -> pa.Schema:
    """FRAME_SCHEMA with the ego columns (whether or not the format module lists them yet), or without."""
    schema = FRAME_SCHEMA
    for name in EGO_COLUMNS:
        if ego and name not in schema.names:
            schema = schema.append(pa.field(name, pa.list_(pa.float64(), 4), nullable=False))
        if not ego and name in schema.names:
            schema = schema.remove(schema.get_field_index(name))
    return schema


def _stats(tables: list[pa.Table]) -> dict[str, object]:
    frames = pa.concat_tables(tables)
    train = frames.filter(pc.equal(frames["split"], "train"))
    columns: dict[str, object] = {}
    for name in dict.fromkeys((*STATS_COLUMNS, *EGO_COLUMNS)):
        if name not in train.column_names:
            continue
        values = np.asarray(train[name].to_pylist(), dtype=np.float64)
        for i, column in enumerate(values.T if values.ndim == 2 else [values]):
            key = f"{name}[{i}]" if values.ndim == 2 else name
            columns[key] = {
                "count": len(column),
                "mean": float(column.mean()),
                "std": float(column.std()),
                "min": float(column.min()),
                "max": float(column.max()),
            }
    return {"split": "train", "columns": columns}


def write_tiny_dataset(
    root: Path,
    episodes: tuple[EpisodeSpec, ...] = DEFAULT_EPISODES,
    *,
    row_group_frames: int = 8,
    image_size: int = 256,
    seed: int = 0,
    ego: bool = True,
    targets: bool = False,
    fps: float = 20.0,
) -> Path:
    """Write the dataset under `root` (created) and return `root`; `ego=False`: one from before the
    ego columns; `targets=True`: with the driving targets (else null); `fps`: the camera rate."""
    interval_ns = round(1e9 / fps)
    (root / "data").mkdir(parents=True, exist_ok=True)
    (root / "meta").mkdir(exist_ok=True)
    tables, shards = [], []
    for index, spec in enumerate(episodes):
        schema = _frame_schema(ego)
        rows = _episode_rows(index, spec, image_size, seed, ego, targets, interval_ns)
        for field in schema:  # columns the format gained that these tests do not use: null
            if field.name not in rows and field.nullable:
                rows[field.name] = [None] * spec.frames
        table = pa.Table.from_pydict(rows, schema=schema)
        name = shard_path(spec.splits[0][0], index)
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, root / name, row_group_size=row_group_frames, compression="zstd")
        tables.append(table)
        shards.append(name)
    split_counts = {
        split: {
            "episodes": sum(any(s == split for s, _ in e.splits) for e in episodes),
            "frames": sum(n for e in episodes for s, n in e.splits if s == split),
        }
        for split in SPLITS
    }
    labels = pa.concat_tables(tables).select(["split", "action_class"]).to_pydict()
    histogram = {
        split: [
            sum(
                1
                for s, c in zip(labels["split"], labels["action_class"], strict=True)
                if s == split and c == k
            )
            for k in range(9)
        ]
        for split in SPLITS
    }
    info = {
        "format_version": FORMAT_VERSION,
        "shards": shards,
        "image": {"height": image_size, "width": image_size, "channels": 1, "codec": "png"},
        "fps": fps,
        "episodes": len(episodes),
        "frames": sum(e.frames for e in episodes),
        "splits": split_counts,
        "class_table": class_table(),
        "class_histogram": histogram,
    }
    _write_json(root / INFO_PATH, info)
    _write_json(root / STATS_PATH, _stats(tables))
    _write_json(root / PROVENANCE_PATH, {"recipe_id": f"tiny-recipe-{seed}", "config": {"seed": seed}})
    rows = (
        _episode_row(i, spec, name, interval_ns)
        for i, (spec, name) in enumerate(zip(episodes, shards, strict=True))
    )
    write_meta(root, Episodes(tuple(rows)))
    listed = [*shards, INFO_PATH, STATS_PATH, PROVENANCE_PATH, EPISODES_PATH]
    files = [FileEntry(path=n, size=(root / n).stat().st_size, sha256=sha256_file(root / n)) for n in listed]
    # the version id as a build computes it: readers check it against the list
    _write_json(
        root / MANIFEST_PATH, {"version_id": version_id_of(files), "files": [f.to_json() for f in files]}
    )
    return root


def _episode_row(index: int, spec: EpisodeSpec, shard: str, interval_ns: int) -> EpisodeRow:
    """The episode table's row: its one shard (of every split it has frames in) and its frames."""
    t_start = 1_000_000_000 * (index + 1)
    return EpisodeRow(
        episode_id=spec.episode_id, episode_index=index, shards=(shard,), frames=spec.frames,
        camera_frames=spec.frames, t_start_ns=t_start, t_end_ns=t_start + spec.frames * interval_ns,
        camera_stamp_source="simulation", split_frames={s: sum(n for x, n in spec.splits if x == s) for s in SPLITS},
        source_files=(), source_sha256=(), dropped="{}", notes="{}", ekf_position_rmse_m=None,
        ekf_speed_rmse_mps=None, ekf_fix_residual_rms_m=0.0, gnss_gaps=0, ekf_origin_lat_deg=0.0,
        ekf_origin_lon_deg=0.0, ekf_origin_alt_m=0.0,
    )  # fmt: skip


def _write_json(path: Path, data: object) -> None:
    path.write_text(json.dumps(data, sort_keys=True, indent=2) + "\n")
