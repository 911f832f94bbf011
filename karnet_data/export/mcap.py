"""Export episodes to MCAP for Foxglove: camera frames, EKF states, aligned signals and action classes.

Every message is JSON (schema encoding `jsonschema`). The camera uses Foxglove's `foxglove.CompressedImage`
so the Image panel shows it, GNSS uses `foxglove.LocationFix` for the Map panel, and the rest are flat
numeric objects for the Plot panel (`/ekf/corrected.east_m`).

The bytes depend only on the dataset: a fixed profile and library string in the header, log and publish
time from the frame's `t_ns`, sequence numbers from its `frame_index`, sorted JSON keys, a fixed chunk
size and compression, and no wall clock anywhere. MCAP files are derived views: writing them into a
dataset lists them in the manifest but never changes its version id.
"""

from __future__ import annotations

import base64
import json
import math
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from karnet_data import __version__
from karnet_data.config import canonical_json
from karnet_data.errors import DatasetError
from karnet_data.format.dataset import Dataset, open_dataset
from karnet_data.format.metadata import EpisodeRow
from karnet_data.format.schema import (
    GNSS_FIELDS,
    IMU_FIELDS,
    MCAP_DIR,
    STALENESS_FIELDS,
    STATE_FIELDS,
)
from karnet_data.lineage.commit import check_content, refresh_derived
from karnet_data.stages.actions import class_table

PROFILE = ""  # no ROS profile: self-describing JSON messages
LIBRARY = f"karnet {__version__}"  # fixed, unlike mcap's default, so the header never varies by run
CHUNK_BYTES = 1 << 20
COMPRESSION = CompressionType.ZSTD  # zstandard and lz4 are both dependencies of the mcap package
METADATA_NAME = "karnet"
FRAME_BATCH = 256  # frames read from a shard at a time

CAMERA_TOPIC = "/camera/front"
CAMERA_FRAME_ID = "camera_front"
GNSS_FRAME_ID = "gnss"

Row = dict[str, Any]
Message = dict[str, Any]


@dataclass(frozen=True)
class Topic:
    """One channel: its topic, JSON schema, and how a frame row becomes a message (None: no message)."""

    topic: str
    schema_name: str
    schema: dict[str, Any]
    message: Callable[[Row], Message | None]


# --- JSON schemas --------------------------------------------------------------------------------

_TIME_SCHEMA = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
}

# Foxglove's schema, by name and field layout (docs.foxglove.dev, message-schemas/compressed-image).
COMPRESSED_IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage",
    "type": "object",
    "properties": {
        "timestamp": _TIME_SCHEMA,
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
    "required": ["timestamp", "frame_id", "data", "format"],
}

# Foxglove's schema (message-schemas/location-fix); covariance unknown, as the dataset keeps none.
LOCATION_FIX_SCHEMA = {
    "title": "foxglove.LocationFix",
    "type": "object",
    "properties": {
        "timestamp": _TIME_SCHEMA,
        "frame_id": {"type": "string"},
        "latitude": {"type": "number"},
        "longitude": {"type": "number"},
        "altitude": {"type": "number"},
        "position_covariance": {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9},
        "position_covariance_type": {"type": "integer"},
    },
}


def _numbers_schema(title: str, fields: tuple[str, ...], nullable: bool = False) -> dict[str, Any]:
    kind: Any = ["number", "null"] if nullable else "number"
    return {"title": title, "type": "object", "properties": {f: {"type": kind} for f in fields}}


ACTION_SCHEMA = {
    "title": "karnet.Action",
    "type": "object",
    "properties": {
        "class": {"type": "integer", "minimum": 0, "maximum": 8},
        "label": {"type": "string"},
        "steering_rad": {"type": "number"},
        "accel_mps2": {"type": "number"},
    },
}

# --- frame rows to messages ----------------------------------------------------------------------


def _number(value: Any) -> float | None:
    """JSON has no NaN: a missing or non-finite value becomes null."""
    if value is None or not math.isfinite(float(value)):
        return None
    return float(value)


def _stamp(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _image(codec: str) -> Callable[[Row], Message]:
    def message(row: Row) -> Message:
        return {
            "timestamp": _stamp(int(row["t_ns"])),
            "frame_id": CAMERA_FRAME_ID,
            "data": base64.b64encode(row["image"]["bytes"]).decode("ascii"),  # struct<bytes, path>
            "format": codec,
        }

    return message


def _state(column: str) -> Callable[[Row], Message | None]:
    def message(row: Row) -> Message | None:
        values = row[column]
        if values is None:
            return None
        return {name: _number(v) for name, v in zip(STATE_FIELDS, values, strict=True)}

    return message


def _fields(columns: tuple[str, ...], prefix: str = "") -> Callable[[Row], Message]:
    def message(row: Row) -> Message:
        return {c.removeprefix(prefix): _number(row[c]) for c in columns}

    return message


def _location_fix(row: Row) -> Message | None:
    lat, lon, alt = (_number(row[c]) for c in GNSS_FIELDS)
    if lat is None or lon is None:
        return None  # no fix within tolerance at this frame
    return {
        "timestamp": _stamp(int(row["t_ns"])),
        "frame_id": GNSS_FRAME_ID,
        "latitude": lat,
        "longitude": lon,
        "altitude": alt if alt is not None else 0.0,
        "position_covariance": [0.0] * 9,
        "position_covariance_type": 0,  # UNKNOWN
    }


def _staleness(row: Row) -> Message:
    return {c.removeprefix("stale_"): row[c] for c in STALENESS_FIELDS}


def _action(labels: dict[int, str]) -> Callable[[Row], Message]:
    def message(row: Row) -> Message:
        c = int(row["action_class"])
        return {
            "class": c,
            "label": labels[c],
            "steering_rad": _number(row["steering_rad"]),
            "accel_mps2": _number(row["accel_mps2"]),
        }

    return message


def topics(codec: str) -> list[Topic]:
    """The channels of an export, in the order their messages are written for each frame."""
    labels = {int(str(r["class"])): str(r["label"]) for r in class_table()}
    state = _numbers_schema("karnet.EkfState", STATE_FIELDS)
    vehicle = ("steering_rad", "accel_mps2", "speed_mps")
    imu_names = tuple(c.removeprefix("imu_") for c in IMU_FIELDS)
    stale_names = tuple(c.removeprefix("stale_") for c in STALENESS_FIELDS)
    return [
        Topic(CAMERA_TOPIC, "foxglove.CompressedImage", COMPRESSED_IMAGE_SCHEMA, _image(codec)),
        Topic("/ekf/corrected", "karnet.EkfState", state, _state("ekf_corrected")),
        Topic("/ekf/predicted", "karnet.EkfState", state, _state("ekf_predicted")),
        Topic("/truth", "karnet.EkfState", state, _state("truth_state")),
        Topic("/imu", "karnet.Imu", _numbers_schema("karnet.Imu", imu_names), _fields(IMU_FIELDS, "imu_")),
        Topic("/gnss", "foxglove.LocationFix", LOCATION_FIX_SCHEMA, _location_fix),
        Topic("/vehicle", "karnet.Vehicle", _numbers_schema("karnet.Vehicle", vehicle), _fields(vehicle)),
        Topic("/action", "karnet.Action", ACTION_SCHEMA, _action(labels)),
        Topic(
            "/align/staleness_ns",
            "karnet.Staleness",
            _numbers_schema("karnet.Staleness", stale_names, nullable=True),
            _staleness,
        ),
    ]


def _json_bytes(data: Any) -> bytes:
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


# --- reading the dataset -------------------------------------------------------------------------


def episode_ids(ds: Dataset) -> list[str]:
    return [str(e) for e in ds.episodes().column("episode_id").to_pylist()]


def _frames(ds: Dataset, episode: EpisodeRow) -> Iterator[Row]:
    # an episode's shards, one per split it has frames in, listed in time order (train first)
    for relpath in episode.shards:
        shard = ds.root / relpath
        if not shard.is_file():
            raise DatasetError(
                f"{shard}: missing shard of episode {episode.episode_id!r}; "
                f"check with `karnet dataset verify {ds.root}`"
            )
        table = ds.read_shard(relpath).table  # sha256 checked on this first read
        for batch in table.to_batches(max_chunksize=FRAME_BATCH):
            for row in batch.to_pylist():
                if row["episode_id"] == episode.episode_id:
                    yield row


def _metadata(ds: Dataset, episode_id: str) -> dict[str, str]:
    return {
        "episode_id": episode_id,
        "format_version": ds.info.format_version,
        "version_id": ds.version_id,
        "recipe_id": ds.recipe_id,
        "recipe": canonical_json(ds.provenance),
    }


# --- writing -------------------------------------------------------------------------------------


def _register(writer: Writer, channels: list[Topic]) -> dict[str, int]:
    schema_ids: dict[str, int] = {}
    channel_ids: dict[str, int] = {}
    for t in channels:
        if t.schema_name not in schema_ids:
            schema_ids[t.schema_name] = writer.register_schema(
                name=t.schema_name, encoding=SchemaEncoding.JSONSchema, data=_json_bytes(t.schema)
            )
        channel_ids[t.topic] = writer.register_channel(
            topic=t.topic, message_encoding=MessageEncoding.JSON, schema_id=schema_ids[t.schema_name]
        )
    return channel_ids


def _write(stream: IO[bytes], ds: Dataset, episode: EpisodeRow) -> int:
    writer = Writer(stream, chunk_size=CHUNK_BYTES, compression=COMPRESSION)
    writer.start(profile=PROFILE, library=LIBRARY)
    channels = topics(ds.info.image.codec)
    ids = _register(writer, channels)
    writer.add_metadata(METADATA_NAME, _metadata(ds, episode.episode_id))
    frames = 0
    for row in _frames(ds, episode):
        t_ns, sequence = int(row["t_ns"]), int(row["frame_index"])
        for t in channels:
            message = t.message(row)
            if message is not None:
                writer.add_message(
                    ids[t.topic],
                    log_time=t_ns,
                    data=_json_bytes(message),
                    publish_time=t_ns,
                    sequence=sequence,
                )
        frames += 1
    writer.finish()  # type: ignore[no-untyped-call]  # mcap leaves finish() unannotated
    return frames


def write_episode_mcap(ds: Dataset, episode_id: str, out: Path, *, overwrite: bool = False) -> Path:
    """Write one episode to `out` (replaced only once complete, and only with `overwrite`); return `out`."""
    episode = ds.episode(episode_id)
    if out.is_dir():
        raise DatasetError(f"{out}: is a folder; pass a file name such as {out / (episode_id + '.mcap')}")
    _refuse_existing([out], overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:
        with tmp.open("wb") as stream:
            _write(stream, ds, episode)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return out


def _refuse_existing(paths: list[Path], overwrite: bool) -> None:
    existing = [p for p in paths if p.exists()]
    if existing and not overwrite:
        more = f" and {len(existing) - 1} more" if len(existing) > 1 else ""
        raise DatasetError(f"{existing[0]}{more}: already exists; pass --overwrite to replace it")


def export_mcap_files(
    ds: Dataset, folder: Path, on_episode: Callable[[str], None] | None = None, *, overwrite: bool = False
) -> list[Path]:
    """Write `folder/<episode_id>.mcap` for every episode, in episode order.

    Existing files of those names are replaced only with `overwrite` (checked before writing any);
    other files in `folder` are never touched.
    """
    if folder.exists() and not folder.is_dir():
        raise DatasetError(f"{folder}: exists and is not a folder; pass a folder to --out with --all")
    ids = episode_ids(ds)
    _refuse_existing([folder / f"{e}.mcap" for e in ids], overwrite)
    paths = []
    for episode_id in ids:
        paths.append(write_episode_mcap(ds, episode_id, folder / f"{episode_id}.mcap", overwrite=True))
        if on_episode is not None:
            on_episode(episode_id)
    return paths


def export_dataset_mcap(root: Path, on_episode: Callable[[str], None] | None = None) -> list[Path]:
    """Write `mcap/<episode_id>.mcap` inside a dataset, then refresh its card and manifest.

    Refused when the content files no longer match the manifest, so a refresh never blesses damage.
    """
    ds = open_dataset(root)
    check_content(ds)
    paths = export_mcap_files(ds, root / MCAP_DIR, on_episode, overwrite=True)  # the dataset's own views
    refresh_derived(root, check=False)
    return paths
