"""The on-disk format as named constants: paths, the frame and episode schemas, the class table.

Readers (the model package, `karnet dataset`, MCAP export) use these names rather than string literals.
"""

from __future__ import annotations

from collections.abc import Sequence

import pyarrow as pa

from karnet_data import FORMAT_VERSION
from karnet_data.format.features import HF_METADATA_KEY, hf_features, hf_metadata

DATA_DIR = "data"
META_DIR = "meta"
MCAP_DIR = "mcap"
SHEETS_DIR = "sheets"  # contact sheets, `karnet dataset show` (export/sheet.py)
# Shards grouped by split (the folders `datasets` and the card's `configs` read); index = episode index.
SHARD_PATTERN = "data/{split}/shard-{index:05d}.parquet"
INFO_PATH = "meta/info.json"
EPISODES_PATH = "meta/episodes.parquet"
STATS_PATH = "meta/stats.json"
PROVENANCE_PATH = "meta/provenance.json"
MANIFEST_PATH = "meta/manifest.json"
CARD_PATH = "README.md"


def shard_path(split: str, index: int) -> str:
    """A shard's path inside the dataset: `data/{split}/shard-{index:05d}.parquet`."""
    return SHARD_PATTERN.format(split=split, index=index)


def split_name(name: str) -> str:
    """A split name as typed (`val` accepted for `validation`); unknown names pass through to be refused."""
    return SPLIT_ALIASES.get(name, name)


def is_derived(relpath: str) -> bool:
    """The card, MCAP files and contact sheets: views regenerated from the content, listed in the manifest
    and checked, but never read as data and left out of the version id."""
    return relpath == CARD_PATH or relpath.startswith((f"{MCAP_DIR}/", f"{SHEETS_DIR}/"))


SPLITS = ("train", "validation", "test")  # as the Hugging Face ecosystem names them
SPLIT_ALIASES = {"val": "validation"}  # format 1's name, still accepted where a user types a split
NUM_CLASSES = 9
# The action classes' names, 3 * steering bin + accel bin (stages.actions.class_table's labels).
CLASS_NAMES = tuple(
    f"{steer}+{accel}" for steer in ("right", "straight", "left") for accel in ("brake", "keep", "accelerate")
)
# The waypoint network's commands (stages.targets.Command, in its order).
COMMAND_NAMES = ("follow", "left", "right", "straight")
STATE_COLUMNS = ("ekf_corrected", "ekf_predicted")  # [east m, north m, v_east m/s, v_north m/s]
STATE_FIELDS = ("east_m", "north_m", "v_east_mps", "v_north_mps")
# The same EKF state in the vehicle's own frame: independent of where the car is and which way it heads.
EGO_COLUMNS = ("ego_corrected", "ego_predicted")
EGO_FIELDS = ("speed_mps", "accel_long_mps2", "accel_lat_mps2", "yaw_rate_radps")
# State representations a model can read: "paper" is the paper's [p, v], "ego" the vehicle-frame one.
STATE_FORMS = {"paper": STATE_COLUMNS, "ego": EGO_COLUMNS}

# Aligned sensor values, one column each, so a shard reads with pyarrow alone.
IMU_FIELDS = ("imu_ax_mps2", "imu_ay_mps2", "imu_az_mps2", "imu_wx_radps", "imu_wy_radps", "imu_wz_radps")
GNSS_FIELDS = ("gnss_lat_deg", "gnss_lon_deg", "gnss_alt_m")  # null where the fix is staler than tolerance
TARGET_COLUMNS = ("waypoints", "speed_ahead_mps", "command")  # stages.targets defines them
ALIGNED_SIGNALS = ("imu", "gnss", "steering", "accel", "speed")
STALENESS_FIELDS = tuple(f"stale_{name}_ns" for name in ALIGNED_SIGNALS)

_state = pa.list_(pa.float64(), 4)
# An encoded frame (PNG/JPEG) and its name (null): the layout `datasets` decodes as Image().
IMAGE_TYPE = pa.struct([pa.field("bytes", pa.binary()), pa.field("path", pa.string())])

# The columns with what each promises (nullable or not): info.json's "schema" table.
FRAME_FIELDS = pa.schema(
    [
        pa.field("episode_id", pa.string(), nullable=False),
        pa.field("frame_index", pa.int32(), nullable=False),
        pa.field("t_ns", pa.int64(), nullable=False),
        pa.field("image", IMAGE_TYPE, nullable=False),
        pa.field("steering_rad", pa.float64(), nullable=False),
        pa.field("accel_mps2", pa.float64(), nullable=False),
        pa.field("speed_mps", pa.float64(), nullable=False),
        pa.field("action_class", pa.int64(), nullable=False),  # int64: a ClassLabel's storage
        *(pa.field(name, pa.float64(), nullable=False) for name in IMU_FIELDS),
        *(pa.field(name, pa.float64(), nullable=True) for name in GNSS_FIELDS),
        pa.field("ekf_corrected", _state, nullable=False),
        pa.field("ekf_predicted", _state, nullable=False),
        pa.field("ego_corrected", _state, nullable=False),  # EGO_FIELDS; stages.ego defines them
        pa.field("ego_predicted", _state, nullable=False),
        pa.field(
            "truth_state", _state, nullable=True
        ),  # simulator truth in the EKF frame; null for real drives
        *(pa.field(name, pa.int64(), nullable=True) for name in STALENESS_FIELDS),
        # Driving targets (stages.targets); null where the horizon runs past the episode's end.
        pa.field("waypoints", pa.list_(pa.float64(), 4), nullable=True),
        pa.field("speed_ahead_mps", pa.float64(), nullable=True),
        pa.field("command", pa.int64(), nullable=True),  # int64: a ClassLabel's storage (format 2.1)
        pa.field("split", pa.string(), nullable=False),
    ]
)


_VECTORS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {  # a list column's components and units
    **dict.fromkeys((*STATE_COLUMNS, "truth_state"), (STATE_FIELDS, ("m", "m", "m/s", "m/s"))),
    **dict.fromkeys(EGO_COLUMNS, (EGO_FIELDS, ("m/s", "m/s^2", "m/s^2", "rad/s"))),
    "waypoints": (("x1_m", "y1_m", "x2_m", "y2_m"), ("m", "m", "m", "m")),  # stages.targets
}
_CLASSES = {"action_class": CLASS_NAMES, "command": COMMAND_NAMES, "split": SPLITS}
_UNIT_SUFFIXES = {
    "_ns": "ns",
    "_rad": "rad",
    "_radps": "rad/s",
    "_mps2": "m/s^2",
    "_mps": "m/s",
    "_deg": "deg",
    "_m": "m",
}


def _unit(name: str) -> str | None:
    """A scalar column's unit, from the suffix every karnet column name carries (None: no unit)."""
    return next((unit for suffix, unit in _UNIT_SUFFIXES.items() if name.endswith(suffix)), None)


def column_details(field: pa.Field) -> dict[str, object]:
    """A frame column as info.json lists it: name, Arrow type, nullable, and shape, names and unit (a list
    column's `names` are its components and `unit` one per component; a class column's are its classes)."""
    row: dict[str, object] = {"name": field.name, "type": str(field.type), "nullable": field.nullable}
    if field.name in _VECTORS:
        components, units = _VECTORS[field.name]
        return row | {"shape": [len(components)], "names": list(components), "unit": list(units)}
    if field.name == "image":  # an encoded frame: info.image gives its size
        return row | {"shape": None, "names": None, "unit": None}
    names = list(_CLASSES[field.name]) if field.name in _CLASSES else None
    return row | {"shape": [], "names": names, "unit": _unit(field.name)}


def schema_table() -> list[dict[str, object]]:
    """The frame columns as info.json lists them (`column_details`)."""
    return [column_details(f) for f in FRAME_FIELDS]


FRAME_FEATURES = hf_features(
    FRAME_FIELDS, images=("image",), class_labels={"action_class": CLASS_NAMES, "command": COMMAND_NAMES}
)
# What a shard's file declares: every field nullable, as `datasets` writes them (it takes the features of
# the metadata only for fields equal to its own, nullability included), and the features in the metadata.
FRAME_SCHEMA = pa.schema(
    [f.with_nullable(True) for f in FRAME_FIELDS],
    metadata={"karnet.format_version": FORMAT_VERSION, HF_METADATA_KEY: hf_metadata(FRAME_FEATURES)},
)


def frame_schema(names: Sequence[str]) -> pa.Schema:
    """FRAME_SCHEMA restricted to the columns `names` has (a dataset built before some existed)."""
    kept = [f for f in FRAME_SCHEMA if f.name in set(names)]
    features = {f.name: FRAME_FEATURES[f.name] for f in kept}
    return pa.schema(
        kept, metadata={"karnet.format_version": FORMAT_VERSION, HF_METADATA_KEY: hf_metadata(features)}
    )


# meta/episodes.parquet: one row per episode (lists of source files, JSON text for the open-ended dicts).
EPISODE_SCHEMA = pa.schema(
    [
        ("episode_id", pa.string()),
        ("episode_index", pa.int32()),
        ("shards", pa.list_(pa.string())),  # one per split the episode has frames in
        ("frames", pa.int64()),
        ("camera_frames", pa.int64()),
        ("t_start_ns", pa.int64()),
        ("t_end_ns", pa.int64()),
        ("camera_stamp_source", pa.string()),
        *((f"frames_{s}", pa.int64()) for s in SPLITS),
        ("source_files", pa.list_(pa.string())),
        ("source_sha256", pa.list_(pa.string())),
        ("dropped", pa.string()),
        ("notes", pa.string()),
        ("ekf_position_rmse_m", pa.float64()),
        ("ekf_speed_rmse_mps", pa.float64()),
        ("ekf_fix_residual_rms_m", pa.float64()),
        ("gnss_gaps", pa.int64()),
        ("ekf_origin_lat_deg", pa.float64()),
        ("ekf_origin_lon_deg", pa.float64()),
        ("ekf_origin_alt_m", pa.float64()),
    ]
)

# Columns whose train-split statistics go into stats.json (list columns expand to name[i]).
STATS_COLUMNS = (
    "steering_rad",
    "accel_mps2",
    "speed_mps",
    *IMU_FIELDS,
    "ekf_corrected",
    "ekf_predicted",
    *EGO_COLUMNS,
)
