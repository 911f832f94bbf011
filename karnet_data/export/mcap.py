"""Export episodes to MCAP for Foxglove: camera frames, the EKF pose, GNSS fixes, aligned signals and
action classes.

Foxglove's own messages are encoded with the schemas Foxglove publishes (the `foxglove-schemas-protobuf`
package; protobuf, each schema the FileDescriptorSet of its message), so its panels recognise them:

    /camera/front  foxglove.CompressedImage  every frame's PNG (the Image panel)
    /tf            foxglove.FrameTransform   `world` -> `base_link`, every frame (the 3D panel)
    /ekf/pose      foxglove.PoseInFrame      the same EKF pose in `world`, every frame (the 3D panel)
    /gnss          foxglove.LocationFix      each fix once, at its own time, with its covariance (the Map)

`world` is the episode's ENU frame (x east, y north, z up; its origin the EKF's, at the first fix) and
`base_link` the car (x forward, y left). The EKF state holds no attitude: the pose's heading is the
direction of the EKF velocity, held while the car is slower than MIN_HEADING_SPEED_MPS (before it first
moves, its first moving heading); its height is 0. The dataset keeps no covariance of a fix, so a fix
carries the one the EKF assumed for it (the recipe's `ekf.gnss_sigma_m` east and north,
`ekf.gnss_vertical_sigma_m` up; type APPROXIMATED), and its time comes back from the alignment's
staleness (see `gnss_fixes`).

The rest are karnet's own flat JSON objects (schema encoding `jsonschema`) for the Plot panel
(`/ekf/corrected.east_m`): the EKF states, the simulator's truth, IMU, vehicle signals, action class and
staleness.

The bytes depend only on the dataset: a fixed profile and library string in the header, log and publish
time from the frame's `t_ns` (a fix's own time for /gnss), sequence numbers from its `frame_index` (a
fix's index for /gnss), sorted JSON keys, deterministic protobuf, a fixed chunk size and compression, and
no wall clock anywhere. MCAP files are derived views: writing them into a dataset lists them in the
manifest but never changes its version id.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import pyarrow as pa
import pyarrow.compute as pc
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from google.protobuf.message import Message as ProtoMessage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from karnet_data import __version__
from karnet_data.config import canonical_json
from karnet_data.errors import DatasetError, writing
from karnet_data.export.overwrite import mcap_with_metadata, refuse_existing
from karnet_data.files import discard
from karnet_data.format.dataset import Dataset, open_dataset
from karnet_data.format.metadata import EpisodeRow
from karnet_data.format.schema import (
    GNSS_FIELDS,
    IMU_FIELDS,
    MCAP_DIR,
    PROVENANCE_PATH,
    STALENESS_FIELDS,
    STATE_FIELDS,
)
from karnet_data.lineage.commit import check_content, refresh_derived
from karnet_data.stages.actions import class_table
from karnet_data.stages.align import AlignMethod
from karnet_data.stages.recipe import recorded_config

PROFILE = ""  # no ROS profile: self-describing protobuf and JSON messages
LIBRARY = f"karnet {__version__}"  # fixed, unlike mcap's default, so the header never varies by run
CHUNK_BYTES = 1 << 20
COMPRESSION = CompressionType.ZSTD  # zstandard and lz4 are both dependencies of the mcap package
METADATA_NAME = "karnet"
FRAME_BATCH = 256  # frames read from a shard at a time
NS_PER_S = 1_000_000_000

CAMERA_TOPIC = "/camera/front"
TRANSFORM_TOPIC = "/tf"
POSE_TOPIC = "/ekf/pose"
GNSS_TOPIC = "/gnss"
CAMERA_FRAME_ID = "camera_front"
GNSS_FRAME_ID = "gnss"
WORLD_FRAME_ID = "world"  # the episode's ENU frame, fixed
CAR_FRAME_ID = "base_link"
MIN_HEADING_SPEED_MPS = 0.5  # slower, the velocity's direction is noise: the heading is held
HEADING_KEY = "_heading_rad"  # the heading of `headings`, added to each frame row before it is encoded
TRACK_COLUMNS = ("t_ns", *GNSS_FIELDS, "stale_gnss_ns", "ekf_corrected")

Row = dict[str, Any]
Message = dict[str, Any]


@dataclass(frozen=True)
class Topic:
    """One channel: its topic, schema (name, encoding, bytes) and message encoding, and how a frame row
    becomes a message's bytes (None: no message at this frame)."""

    topic: str
    schema_name: str
    schema_encoding: str
    schema: bytes
    message_encoding: str
    encode: Callable[[Row], bytes | None]


# --- Foxglove's published schemas (protobuf) -----------------------------------------------------


def file_descriptor_set(kind: type[ProtoMessage]) -> bytes:
    """A protobuf message's schema as MCAP and Foxglove want it: the FileDescriptorSet of its .proto file
    and every file that file imports, dependencies first."""
    files = FileDescriptorSet()
    seen: set[str] = set()

    def add(file: FileDescriptor) -> None:
        if file.name in seen:
            return
        seen.add(file.name)
        for dependency in file.dependencies:
            add(dependency)
        file.CopyToProto(files.file.add())

    add(kind.DESCRIPTOR.file)
    return bytes(files.SerializeToString(deterministic=True))


def _foxglove(topic: str, kind: type[ProtoMessage], message: Callable[[Row], ProtoMessage | None]) -> Topic:
    def encode(row: Row) -> bytes | None:
        built = message(row)
        return None if built is None else built.SerializeToString(deterministic=True)

    return Topic(
        topic, kind.DESCRIPTOR.full_name, SchemaEncoding.Protobuf, file_descriptor_set(kind),
        MessageEncoding.Protobuf, encode,
    )  # fmt: skip


def _timestamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=t_ns // NS_PER_S, nanos=t_ns % NS_PER_S)


def _image(codec: str) -> Callable[[Row], CompressedImage]:
    def message(row: Row) -> CompressedImage:
        return CompressedImage(
            timestamp=_timestamp(int(row["t_ns"])),
            frame_id=CAMERA_FRAME_ID,
            data=row["image"]["bytes"],  # struct<bytes, path>
            format=codec,
        )

    return message


def _pose(row: Row) -> Pose | None:
    """The car in `world`: the corrected EKF position at height 0, turned by the frame's heading."""
    state = row["ekf_corrected"]
    if state is None or not (math.isfinite(state[0]) and math.isfinite(state[1])):
        return None
    half = 0.5 * float(row[HEADING_KEY])  # a rotation about z (up)
    return Pose(
        position=Vector3(x=float(state[0]), y=float(state[1]), z=0.0),
        orientation=Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half)),
    )


def _pose_in_frame(row: Row) -> PoseInFrame | None:
    pose = _pose(row)
    if pose is None:
        return None
    return PoseInFrame(timestamp=_timestamp(int(row["t_ns"])), frame_id=WORLD_FRAME_ID, pose=pose)


def _transform(row: Row) -> FrameTransform | None:
    pose = _pose(row)
    if pose is None:
        return None
    return FrameTransform(
        timestamp=_timestamp(int(row["t_ns"])),
        parent_frame_id=WORLD_FRAME_ID,
        child_frame_id=CAR_FRAME_ID,
        translation=pose.position,
        rotation=pose.orientation,
    )


@dataclass(frozen=True)
class Fix:
    """One GNSS fix of an episode, at its own time."""

    t_ns: int
    latitude_deg: float
    longitude_deg: float
    altitude_m: float


def gnss_fixes(
    t_ns: Sequence[int],
    gnss: Sequence[tuple[float | None, float | None, float | None]],
    stale_ns: Sequence[int | None],
    method: AlignMethod = AlignMethod.NEAREST,
) -> list[Fix]:
    """The fixes behind an episode's aligned GNSS columns (per frame: lat, lon, alt and the staleness),
    each once, in time order.

    Alignment gives a frame a fix and the distance to it (unsigned): under `previous` the fix's time is
    `t - stale`; under `nearest` it is `t - stale` or `t + stale` of every frame that took it, so
    consecutive frames with the same values and a common candidate time took one fix (one that a single
    frame took, at a distance, is placed at the earlier candidate). Under `linear` the values are
    interpolated, not fixes: each frame's is then placed at the frame's own time.
    """
    fixes: list[Fix] = []
    values: tuple[float, float, float] | None = None
    times: set[int] = set()

    def close() -> None:
        if values is not None:
            fixes.append(Fix(min(times), *values))

    for t, (lat, lon, alt), stale in zip(t_ns, gnss, stale_ns, strict=True):
        if lat is None or lon is None or stale is None or not (math.isfinite(lat) and math.isfinite(lon)):
            close()
            values = None
            continue
        mine = _fix_times(t, stale, method)
        here = (float(lat), float(lon), float(alt) if alt is not None and math.isfinite(alt) else 0.0)
        if here == values and times & mine:
            times &= mine
            continue
        close()
        values, times = here, mine
    close()
    return fixes


def _fix_times(t_ns: int, stale_ns: int, method: AlignMethod) -> set[int]:
    """Where the fix a frame took can lie, by how the signal was aligned (see `gnss_fixes`)."""
    if method is AlignMethod.PREVIOUS:
        return {t_ns - stale_ns}
    if method is AlignMethod.NEAREST:
        return {t_ns - stale_ns, t_ns + stale_ns}
    return {t_ns}


def headings(states: Sequence[Sequence[float] | None]) -> list[float]:
    """Per frame, the direction of the EKF velocity (rad, counter-clockwise from east), held while the car
    is slower than MIN_HEADING_SPEED_MPS; before it first moves, its first moving heading (0, east, for
    an episode that never moves)."""
    moving: list[float | None] = []
    for state in states:
        v_east, v_north = (math.nan, math.nan) if state is None else (state[2], state[3])
        fast = math.hypot(v_east, v_north) >= MIN_HEADING_SPEED_MPS  # False for NaN
        moving.append(math.atan2(v_north, v_east) if fast else None)
    held = next((h for h in moving if h is not None), 0.0)
    out = []
    for heading in moving:
        held = heading if heading is not None else held
        out.append(held)
    return out


def _gnss_noise(ds: Dataset) -> tuple[list[float], int, AlignMethod]:
    """The covariance (ENU, row-major) and its type for every fix, and how GNSS was aligned: from the
    recorded recipe (UNKNOWN, and nearest, for a hand-made dataset that records none)."""
    if ds.recipe.config is None:
        return [0.0] * 9, LocationFix.PositionCovarianceType.UNKNOWN, AlignMethod.NEAREST
    config = recorded_config(ds.recipe.config, f"{ds.show(PROVENANCE_PATH)}: config")
    h, v = config.ekf.gnss_sigma_m**2, config.ekf.gnss_vertical_sigma_m**2
    covariance = [h, 0.0, 0.0, 0.0, h, 0.0, 0.0, 0.0, v]
    return covariance, LocationFix.PositionCovarianceType.APPROXIMATED, config.align.gnss.method


def _location_fix(fix: Fix, covariance: list[float], kind: int) -> LocationFix:
    return LocationFix(
        timestamp=_timestamp(fix.t_ns),
        frame_id=GNSS_FRAME_ID,
        latitude=fix.latitude_deg,
        longitude=fix.longitude_deg,
        altitude=fix.altitude_m,
        position_covariance=covariance,
        position_covariance_type=kind,  # type: ignore[arg-type]  # the enum's int, as protobuf takes it
    )


# --- karnet's own JSON messages ------------------------------------------------------------------

_TIME_SCHEMA = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
}

# foxglove.CompressedImage as JSON, for writers of JSON messages (the closed loop's episode MCAP); its
# fields are those of Foxglove's published schema (a test compares them). The export writes protobuf.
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


def _json(topic: str, schema: dict[str, Any], message: Callable[[Row], Message | None]) -> Topic:
    def encode(row: Row) -> bytes | None:
        built = message(row)
        return None if built is None else _json_bytes(built)

    return Topic(
        topic, str(schema["title"]), SchemaEncoding.JSONSchema, _json_bytes(schema), MessageEncoding.JSON,
        encode,
    )  # fmt: skip


def _number(value: Any) -> float | None:
    """JSON has no NaN: a missing or non-finite value becomes null."""
    if value is None or not math.isfinite(float(value)):
        return None
    return float(value)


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
    """The channels with a message per frame, in the order their messages are written for each frame
    (/gnss, at the fix times, is written between them: `GNSS_TOPIC`)."""
    labels = {int(str(r["class"])): str(r["label"]) for r in class_table()}
    state = _numbers_schema("karnet.EkfState", STATE_FIELDS)
    vehicle = ("steering_rad", "accel_mps2", "speed_mps")
    imu_names = tuple(c.removeprefix("imu_") for c in IMU_FIELDS)
    stale_names = tuple(c.removeprefix("stale_") for c in STALENESS_FIELDS)
    return [
        _foxglove(CAMERA_TOPIC, CompressedImage, _image(codec)),
        _foxglove(TRANSFORM_TOPIC, FrameTransform, _transform),
        _foxglove(POSE_TOPIC, PoseInFrame, _pose_in_frame),
        _json("/ekf/corrected", state, _state("ekf_corrected")),
        _json("/ekf/predicted", state, _state("ekf_predicted")),
        _json("/truth", state, _state("truth_state")),
        _json("/imu", _numbers_schema("karnet.Imu", imu_names), _fields(IMU_FIELDS, "imu_")),
        _json("/vehicle", _numbers_schema("karnet.Vehicle", vehicle), _fields(vehicle)),
        _json("/action", ACTION_SCHEMA, _action(labels)),
        _json(
            "/align/staleness_ns", _numbers_schema("karnet.Staleness", stale_names, nullable=True), _staleness
        ),
    ]


def _json_bytes(data: Any) -> bytes:
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


# --- reading the dataset -------------------------------------------------------------------------


def episode_ids(ds: Dataset) -> list[str]:
    return [str(e) for e in ds.episodes().column("episode_id").to_pylist()]


def _tables(ds: Dataset, episode: EpisodeRow, columns: Sequence[str] | None = None) -> Iterator[pa.Table]:
    """The episode's shards (one per split it has frames in, in time order, train first), as tables of
    its rows; `columns` for a projection (each shard's sha256 is checked on its first read either way)."""
    for relpath in episode.shards:
        shard = ds.root / relpath
        if not shard.is_file():
            raise DatasetError(
                f"{shard}: missing shard of episode {episode.episode_id!r}; "
                f"check with `karnet dataset verify {ds.root}`"
            )
        wanted = None if columns is None else ["episode_id", *columns]
        table = ds.read_shard(relpath, wanted).table
        yield table.filter(pc.equal(table["episode_id"], episode.episode_id))


def _frames(ds: Dataset, episode: EpisodeRow) -> Iterator[Row]:
    for table in _tables(ds, episode):
        for batch in table.to_batches(max_chunksize=FRAME_BATCH):
            yield from batch.to_pylist()


@dataclass(frozen=True)
class Track:
    """What an episode's frames say only together: its GNSS fixes, and each frame's heading."""

    fixes: list[Fix]
    headings_rad: list[float]


def _track(ds: Dataset, episode: EpisodeRow, method: AlignMethod) -> Track:
    table = pa.concat_tables(list(_tables(ds, episode, TRACK_COLUMNS)))
    columns = {name: table[name].to_pylist() for name in TRACK_COLUMNS}
    gnss = list(zip(*(columns[name] for name in GNSS_FIELDS), strict=True))
    fixes = gnss_fixes(columns["t_ns"], gnss, columns["stale_gnss_ns"], method)
    return Track(fixes, headings(columns["ekf_corrected"]))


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
                name=t.schema_name, encoding=t.schema_encoding, data=t.schema
            )
        channel_ids[t.topic] = writer.register_channel(
            topic=t.topic, message_encoding=t.message_encoding, schema_id=schema_ids[t.schema_name]
        )
    return channel_ids


def _write(stream: IO[bytes], ds: Dataset, episode: EpisodeRow) -> int:
    covariance, covariance_type, method = _gnss_noise(ds)
    track = _track(ds, episode, method)
    writer = Writer(stream, chunk_size=CHUNK_BYTES, compression=COMPRESSION)
    writer.start(profile=PROFILE, library=LIBRARY)
    channels = topics(ds.info.image.codec)
    gnss = _foxglove(GNSS_TOPIC, LocationFix, lambda _: None)  # its messages come from the track
    ids = _register(writer, [*channels, gnss])
    writer.add_metadata(METADATA_NAME, _metadata(ds, episode.episode_id))
    next_fix = 0

    def write_fixes(until_ns: float) -> None:  # the fixes up to `until_ns`, in time order
        nonlocal next_fix
        while next_fix < len(track.fixes) and track.fixes[next_fix].t_ns <= until_ns:
            fix = track.fixes[next_fix]
            data = _location_fix(fix, covariance, covariance_type).SerializeToString(deterministic=True)
            writer.add_message(
                ids[GNSS_TOPIC], log_time=fix.t_ns, data=data, publish_time=fix.t_ns, sequence=next_fix
            )
            next_fix += 1

    frames = 0
    for row in _frames(ds, episode):
        t_ns, sequence = int(row["t_ns"]), int(row["frame_index"])
        write_fixes(t_ns)
        row[HEADING_KEY] = track.headings_rad[frames]
        for t in channels:
            data = t.encode(row)
            if data is not None:
                writer.add_message(
                    ids[t.topic], log_time=t_ns, data=data, publish_time=t_ns, sequence=sequence
                )
        frames += 1
    write_fixes(math.inf)  # a fix after the last frame (nearest alignment looks ahead)
    writer.finish()  # type: ignore[no-untyped-call]  # mcap leaves finish() unannotated
    return frames


def write_episode_mcap(ds: Dataset, episode_id: str, out: Path, *, overwrite: bool = False) -> Path:
    """Write one episode to `out` (replaced only once complete, and only with `overwrite`); return `out`."""
    episode = ds.episode(episode_id)
    if out.is_dir():
        raise DatasetError(f"{out}: is a folder; pass a file name such as {out / (episode_id + '.mcap')}")
    _refuse_existing([out], overwrite)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:
        with writing(out):  # a full or read-only disk: one line naming `out`, no temporary file left
            out.parent.mkdir(parents=True, exist_ok=True)
            with tmp.open("wb") as stream:
                _write(stream, ds, episode)
            tmp.replace(out)
    finally:
        discard(tmp)
    return out


def _refuse_existing(paths: list[Path], overwrite: bool) -> None:
    """An existing file only with `overwrite`, and then only an MCAP export of karnet's (never a bag)."""
    refuse_existing(paths, overwrite, mcap_with_metadata(METADATA_NAME), "an MCAP file")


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
