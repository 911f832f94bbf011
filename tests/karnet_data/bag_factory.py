"""Write Udacity-shaped ROS1 bags with rosbags' Writer, from a known trajectory.

Topics, types and rates are those of `reference/udacity.md`: JPEG 640x480 cameras at 20 Hz (frame
intervals 43 to 57 ms), steering / brake-info / throttle / brake reports at 50 Hz, IMU at 100 Hz,
GNSS at 1 Hz. Header stamps are the sensor time; the bag receive time is that plus a random latency,
so a reader that uses the receive time is caught. Definitions of `dbw_mkz_msgs` come from `msgs/`
beside this file (copied from the reference): the factory needs nothing outside the repository.

Each frame shows its index as a 16-bit code in the top row (40x40 blocks, see `frame_index_of`) and
a red and a blue patch whose grey levels tell a correct colour conversion from a swapped one.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from rosbags.interfaces import Connection
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

MSG_DIR = Path(__file__).with_name("msgs")
WIDTH, HEIGHT = 640, 480
WHEELBASE_M = 2.85
STEERING_RATIO = 14.8
LAT0_DEG, LON0_DEG, ALT0_M = 37.4, -122.1, 10.0
EARTH_RADIUS_M = 6_378_137.0
START_NS = 1_477_420_000_000_000_000  # 2016-10-25

CODE_BITS = 16
CODE_BLOCK_PX = 40
RED_PATCH = (slice(200, 260), slice(40, 140))  # BGR (0, 0, 255): grey 76 (0.299 * 255)
BLUE_PATCH = (slice(200, 260), slice(500, 600))  # BGR (255, 0, 0): grey 29 (0.114 * 255)

Compression = Literal["none", "bz2", "lz4"]
Split = Literal["none", "sensor", "time"]

RATES_HZ = {
    "camera": 20.0,
    "steering": 50.0,
    "brake_info": 50.0,
    "throttle": 50.0,
    "brake": 50.0,
    "gear": 20.0,
    "twist": 50.0,
    "imu": 100.0,
    "gnss": 1.0,
}
CAMERA_JITTER_S = 0.0035  # intervals 43 to 57 ms as measured
OTHER_JITTER_S = 0.002


@dataclass(frozen=True, kw_only=True)
class BagSpec:
    """What to write. Defaults give a clean 2016-style drive with one camera."""

    duration_s: float = 3.0
    start_ns: int = START_NS
    seed: int = 0
    compression: Compression = "lz4"
    split: Split = "none"  # "sensor": cameras and vehicle in separate bags; "time": two halves
    cameras: tuple[str, ...] = ("center",)
    raw_encoding: str | None = None  # write sensor_msgs/Image with this encoding instead of JPEG
    raw_row_padding: int = 0  # extra bytes per row (step > width * channels)
    imu_topics: tuple[str, ...] = ("/vehicle/imu/data_raw",)
    gnss_topics: tuple[str, ...] = ("/vehicle/gps/fix",)
    brake_info: bool = True
    twist: bool = False
    extras: bool = True  # throttle, brake and gear reports
    steering_definition: str | None = None  # another SteeringReport definition (driver version)
    texture: float = 0.0  # std of a blurred noise field on each frame: real-sized JPEGs (12: ~50 kB)
    # faults
    corrupt_frames: tuple[int, ...] = ()
    truncated_frames: tuple[int, ...] = ()
    duplicate_frames: tuple[int, ...] = ()
    zero_stamp_frames: tuple[int, ...] = ()
    all_zero_stamps: bool = False  # every header stamp zero (camera and sensors)
    imu_nan: tuple[int, ...] = ()
    imu_swapped: tuple[int, ...] = ()  # swap header stamps of IMU sample i and i + 1
    gnss_gap_s: tuple[float, float] | None = None  # no fixes in [start, end) seconds
    gnss_sigma_m: float = 0.0  # std of the fixes' horizontal noise, per axis
    gnss_bad_fixes: tuple[tuple[int, float, float], ...] = ()  # (fix index, lat, lon) written instead
    empty_frames: tuple[int, ...] = ()  # CompressedImage messages with no data bytes


@dataclass(frozen=True)
class Trajectory:
    """The known motion: speed, road-wheel angle, heading and position as functions of time (s)."""

    def speed_mps(self, t: Any) -> Any:
        return 12.0 + 3.0 * np.sin(2 * np.pi * t / 8.0)

    def accel_mps2(self, t: Any) -> Any:
        return 3.0 * 2 * np.pi / 8.0 * np.cos(2 * np.pi * t / 8.0)

    def steering_rad(self, t: Any) -> Any:
        return 0.15 * np.sin(2 * np.pi * t / 6.0)

    def yaw_rate_radps(self, t: Any) -> Any:
        return self.speed_mps(t) * np.tan(self.steering_rad(t)) / WHEELBASE_M

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """East, north (m) and heading (rad) at times `t`, integrated on a 1 ms grid."""
        grid = np.arange(0.0, float(np.max(t, initial=0.0)) + 0.002, 0.001)
        yaw = np.concatenate(([0.0], np.cumsum(self.yaw_rate_radps(grid[:-1]) * 0.001)))
        v = self.speed_mps(grid)
        east = np.concatenate(([0.0], np.cumsum(v[:-1] * np.cos(yaw[:-1]) * 0.001)))
        north = np.concatenate(([0.0], np.cumsum(v[:-1] * np.sin(yaw[:-1]) * 0.001)))
        return np.interp(t, grid, east), np.interp(t, grid, north), np.interp(t, grid, yaw)


TRAJECTORY = Trajectory()


@dataclass
class Written:
    """What the factory wrote: paths and the ground truth a test compares against."""

    paths: list[Path]
    camera_t_ns: dict[str, np.ndarray]  # per camera: header stamps in write order (faults included)
    frame_index: dict[str, np.ndarray]  # per camera: the index coded into each written frame
    imu_t_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    gnss_t_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    connections: dict[str, tuple[str, str]] = field(default_factory=dict)  # topic -> (type, md5)


@functools.lru_cache(maxsize=4)
def typestore(steering_definition: str | None = None) -> Typestore:
    """ROS1 Noetic types plus the dbw_mkz_msgs definitions in `msgs/`."""
    store = get_typestore(Stores.ROS1_NOETIC)
    types: dict[str, Any] = {}
    for path in sorted(MSG_DIR.glob("*.msg")):
        text = path.read_text()
        if path.stem == "SteeringReport" and steering_definition is not None:
            text = steering_definition
        types.update(get_types_from_msg(text, f"dbw_mkz_msgs/msg/{path.stem}"))
    store.register(types)
    return store


# --- frames -----------------------------------------------------------------------------------


@functools.lru_cache(maxsize=2)
def _texture(std: float) -> np.ndarray:
    noise = np.random.default_rng(7).normal(0.0, 3 * std, (HEIGHT, 2 * WIDTH)).astype(np.float32)
    return cv2.GaussianBlur(noise, (0, 0), 1.5)


def frame_bgr(index: int, t_s: float, texture: float = 0.0) -> np.ndarray:
    """A 640x480 BGR frame: a road offset by the steering, the index code and two colour patches."""
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    image[:, :] = np.linspace(60, 180, WIDTH, dtype=np.uint8)[None, :, None]
    centre = int(WIDTH / 2 + 400 * float(TRAJECTORY.steering_rad(t_s)))
    cv2.fillConvexPoly(
        image,
        np.array([[centre - 30, 300], [centre + 30, 300], [centre + 200, 479], [centre - 200, 479]]),
        (90, 90, 90),
    )
    if texture:
        shift = (index * 37) % WIDTH
        field_ = _texture(texture)[:, shift : shift + WIDTH, None]
        image = np.clip(image + field_, 0, 255).astype(np.uint8)
    image[RED_PATCH] = (0, 0, 255)
    image[BLUE_PATCH] = (255, 0, 0)
    for bit in range(CODE_BITS):
        on = (index >> bit) & 1
        x = bit * CODE_BLOCK_PX
        image[0:CODE_BLOCK_PX, x : x + CODE_BLOCK_PX] = 255 if on else 0
    return image


def frame_index_of(gray: np.ndarray) -> int:
    """The index coded into a decoded grey frame (any size with the same aspect)."""
    scale = gray.shape[1] / WIDTH
    block = CODE_BLOCK_PX * scale
    index = 0
    for bit in range(CODE_BITS):
        y0, y1 = int(block * 0.25), int(block * 0.75)
        x0, x1 = int(bit * block + block * 0.25), int(bit * block + block * 0.75)
        if gray[y0:y1, x0:x1].mean() > 128:
            index |= 1 << bit
    return index


def jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return bytes(buf)


def raw_pixels(bgr: np.ndarray, encoding: str) -> tuple[np.ndarray, int]:
    """Pixel array in `encoding` and its channel count."""
    conversions: dict[str, Callable[[np.ndarray], np.ndarray]] = {
        "bgr8": lambda x: x,
        "rgb8": lambda x: cv2.cvtColor(x, cv2.COLOR_BGR2RGB),
        "mono8": lambda x: cv2.cvtColor(x, cv2.COLOR_BGR2GRAY),
        "bgra8": lambda x: cv2.cvtColor(x, cv2.COLOR_BGR2BGRA),
        "rgba8": lambda x: cv2.cvtColor(x, cv2.COLOR_BGR2RGBA),
    }
    pixels = conversions[encoding](bgr)
    return pixels, 1 if pixels.ndim == 2 else pixels.shape[2]


# --- messages ---------------------------------------------------------------------------------


class _Messages:
    """Builds serialised messages of the types Udacity bags hold."""

    def __init__(self, store: Typestore) -> None:
        self.store = store
        self.seq = 0

    def header(self, t_ns: int, frame_id: str = "") -> Any:
        self.seq += 1
        stamp = self.store.types["builtin_interfaces/msg/Time"](
            sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000
        )
        return self.store.types["std_msgs/msg/Header"](seq=self.seq, stamp=stamp, frame_id=frame_id)

    def serialize(self, msg: Any) -> bytes:
        return bytes(self.store.serialize_ros1(msg, msg.__msgtype__))

    def new(self, typename: str, **kwargs: Any) -> Any:
        return self.store.types[typename](**kwargs)

    def vector3(self, x: float, y: float, z: float) -> Any:
        return self.new("geometry_msgs/msg/Vector3", x=x, y=y, z=z)


def _stamps(rng: np.random.Generator, rate_hz: float, duration_s: float, jitter_s: float) -> np.ndarray:
    """Sensor times (s): nominal ticks plus uniform jitter, strictly inside [0, duration)."""
    nominal = np.arange(0.01, duration_s, 1.0 / rate_hz)
    return np.clip(nominal + rng.uniform(-jitter_s, jitter_s, len(nominal)), 0.0, duration_s)


def _ns(spec: BagSpec, t_s: float) -> int:
    return 0 if spec.all_zero_stamps else spec.start_ns + round(t_s * 1e9)


Record = tuple[int, str, bytes]  # receive time ns, topic, serialised message


def _camera_records(spec: BagSpec, m: _Messages, rng: np.random.Generator, out: Written) -> Iterator[Record]:
    times = _stamps(rng, RATES_HZ["camera"], spec.duration_s, CAMERA_JITTER_S)
    for camera in spec.cameras:
        topic = f"/{camera}_camera/image_color" + ("" if spec.raw_encoding else "/compressed")
        stamps, indices = [], []
        for index, t_s in enumerate(times):
            header_ns = 0 if index in spec.zero_stamp_frames else _ns(spec, t_s)
            receive_ns = spec.start_ns + round((t_s + rng.uniform(0.005, 0.02)) * 1e9)
            data = _camera_message(spec, m, index, t_s, header_ns, camera)
            copies = 2 if index in spec.duplicate_frames else 1
            for copy in range(copies):
                stamps.append(header_ns)
                indices.append(index)
                yield receive_ns + copy * 1000, topic, data
        out.camera_t_ns[camera] = np.array(stamps, np.int64)
        out.frame_index[camera] = np.array(indices, np.int64)


def _camera_message(
    spec: BagSpec, m: _Messages, index: int, t_s: float, header_ns: int, camera: str
) -> bytes:
    bgr = frame_bgr(index, t_s, spec.texture)
    header = m.header(header_ns, f"{camera}_camera")
    if spec.raw_encoding:
        pixels, channels = raw_pixels(bgr, spec.raw_encoding)
        rows = pixels.reshape(HEIGHT, WIDTH * channels)
        padded = np.zeros((HEIGHT, WIDTH * channels + spec.raw_row_padding), np.uint8)
        padded[:, : WIDTH * channels] = rows
        return m.serialize(
            m.new(
                "sensor_msgs/msg/Image",
                header=header,
                height=HEIGHT,
                width=WIDTH,
                encoding=spec.raw_encoding,
                is_bigendian=0,
                step=padded.shape[1],
                data=padded.reshape(-1),
            )
        )
    data = jpeg(bgr)
    if index in spec.corrupt_frames:
        data = bytes(np.random.default_rng(index).integers(0, 256, len(data), dtype=np.uint8))
    if index in spec.truncated_frames:
        data = data[: len(data) // 2]
    if index in spec.empty_frames:
        data = b""
    return m.serialize(
        m.new(
            "sensor_msgs/msg/CompressedImage",
            header=header,
            format="jpeg",
            data=np.frombuffer(data, np.uint8),
        )
    )


def _periodic(
    spec: BagSpec,
    rng: np.random.Generator,
    rate_key: str,
    topic: str,
    build: Callable[[int, float], bytes],
) -> Iterator[Record]:
    for t_s in _stamps(rng, RATES_HZ[rate_key], spec.duration_s, OTHER_JITTER_S):
        header_ns = _ns(spec, t_s)
        receive_ns = spec.start_ns + round((t_s + rng.uniform(0.001, 0.01)) * 1e9)
        yield receive_ns, topic, build(header_ns, float(t_s))


def _vehicle_records(spec: BagSpec, m: _Messages, rng: np.random.Generator, out: Written) -> Iterator[Record]:
    tr = TRAJECTORY

    def steering(header_ns: int, t: float) -> bytes:
        fields = {
            "header": m.header(header_ns),
            "steering_wheel_angle": float(STEERING_RATIO * tr.steering_rad(t)),
            "steering_wheel_angle_cmd": 0.0,
            "steering_wheel_torque": 0.5,
            "speed": float(tr.speed_mps(t)),
            "enabled": False,
            "override": False,
            "driver": True,
            "fault_wdc": False,
            "fault_bus1": False,
            "fault_bus2": False,
            "fault_calibration": False,
            "fault_connector": False,
        }
        known = m.store.fielddefs["dbw_mkz_msgs/msg/SteeringReport"][1]
        names = [f[0] for f in known]
        for name in names:
            fields.setdefault(name, 0.0)
        return m.serialize(m.new("dbw_mkz_msgs/msg/SteeringReport", **{k: fields[k] for k in names}))

    def brake_info(header_ns: int, t: float) -> bytes:
        return brake_info_message(m, header_ns, float(tr.accel_mps2(t)))

    yield from _periodic(spec, rng, "steering", "/vehicle/steering_report", steering)
    if spec.brake_info:
        yield from _periodic(spec, rng, "brake_info", "/vehicle/brake_info_report", brake_info)
    if spec.twist:
        yield from _periodic(spec, rng, "twist", "/vehicle/twist", lambda h, t: _twist(m, h, t))
    if spec.extras:
        yield from _extra_records(spec, m, rng)
    for topic in spec.imu_topics:
        yield from _imu_records(spec, m, rng, topic, out)
    for topic in spec.gnss_topics:
        yield from _gnss_records(spec, m, rng, topic, out)


def brake_info_message(m: _Messages, header_ns: int, accel_mps2: float) -> bytes:
    """A dbw_mkz_msgs/BrakeInfoReport whose accel_over_ground is `accel_mps2`."""
    return m.serialize(
        m.new(
            "dbw_mkz_msgs/msg/BrakeInfoReport",
            header=m.header(header_ns),
            brake_torque_request=0.0,
            brake_torque_actual=0.0,
            wheel_torque_actual=100.0,
            accel_over_ground=accel_mps2,
            hsa=m.new("dbw_mkz_msgs/msg/HillStartAssist", status=0, mode=0),
            abs_active=False,
            abs_enabled=True,
            stab_active=False,
            stab_enabled=True,
            trac_active=False,
            trac_enabled=True,
            parking_brake=m.new("dbw_mkz_msgs/msg/ParkingBrake", status=0),
            stationary=False,
        )
    )


def _twist(m: _Messages, header_ns: int, t: float) -> bytes:
    twist = m.new(
        "geometry_msgs/msg/Twist",
        linear=m.vector3(float(TRAJECTORY.speed_mps(t)), 0.0, 0.0),
        angular=m.vector3(0.0, 0.0, float(TRAJECTORY.yaw_rate_radps(t))),
    )
    return m.serialize(m.new("geometry_msgs/msg/TwistStamped", header=m.header(header_ns), twist=twist))


def _extra_records(spec: BagSpec, m: _Messages, rng: np.random.Generator) -> Iterator[Record]:
    def watchdog() -> Any:
        return m.new("dbw_mkz_msgs/msg/WatchdogCounter", source=0)

    def throttle(header_ns: int, t: float) -> bytes:
        return m.serialize(
            m.new(
                "dbw_mkz_msgs/msg/ThrottleReport",
                header=m.header(header_ns),
                pedal_input=0.2,
                pedal_cmd=0.0,
                pedal_output=0.2,
                enabled=False,
                override=False,
                driver=True,
                watchdog_counter=watchdog(),
                fault_wdc=False,
                fault_ch1=False,
                fault_ch2=False,
                fault_connector=False,
            )
        )

    def brake(header_ns: int, t: float) -> bytes:
        names = "boo_input boo_cmd boo_output enabled override driver watchdog_braking"
        faults = "fault_wdc fault_ch1 fault_ch2 fault_boo fault_connector"
        flags = dict.fromkeys(f"{names} {faults}".split(), False)
        return m.serialize(
            m.new(
                "dbw_mkz_msgs/msg/BrakeReport",
                header=m.header(header_ns),
                pedal_input=0.15,
                pedal_cmd=0.0,
                pedal_output=0.15,
                torque_input=0.0,
                torque_cmd=0.0,
                torque_output=0.0,
                watchdog_counter=watchdog(),
                **flags,
            )
        )

    def gear(header_ns: int, t: float) -> bytes:
        return m.serialize(
            m.new(
                "dbw_mkz_msgs/msg/GearReport",
                header=m.header(header_ns),
                state=m.new("dbw_mkz_msgs/msg/Gear", gear=4),
                cmd=m.new("dbw_mkz_msgs/msg/Gear", gear=0),
                override=True,
                fault_bus=False,
            )
        )

    yield from _periodic(spec, rng, "throttle", "/vehicle/throttle_report", throttle)
    yield from _periodic(spec, rng, "brake", "/vehicle/brake_report", brake)
    yield from _periodic(spec, rng, "gear", "/vehicle/gear_report", gear)


def _imu_records(
    spec: BagSpec, m: _Messages, rng: np.random.Generator, topic: str, out: Written
) -> Iterator[Record]:
    tr = TRAJECTORY
    times = _stamps(rng, RATES_HZ["imu"], spec.duration_s, OTHER_JITTER_S)
    _, _, yaw = tr.pose(times)
    header_ns = np.array([_ns(spec, t) for t in times], np.int64)
    for i in spec.imu_swapped:
        header_ns[[i, i + 1]] = header_ns[[i + 1, i]]
    out.imu_t_ns = header_ns
    for i, t in enumerate(times):
        v, w = float(tr.speed_mps(t)), float(tr.yaw_rate_radps(t))
        accel = (float(tr.accel_mps2(t)), v * w, 9.81)
        if i in spec.imu_nan:
            accel = (math.nan, accel[1], accel[2])
        msg = m.new(
            "sensor_msgs/msg/Imu",
            header=m.header(int(header_ns[i]), "imu"),
            orientation=m.new(
                "geometry_msgs/msg/Quaternion",
                x=0.0,
                y=0.0,
                z=math.sin(yaw[i] / 2),
                w=math.cos(yaw[i] / 2),
            ),
            orientation_covariance=np.zeros(9),
            angular_velocity=m.vector3(0.0, 0.0, w),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=m.vector3(*accel),
            linear_acceleration_covariance=np.zeros(9),
        )
        receive_ns = spec.start_ns + round((t + rng.uniform(0.001, 0.005)) * 1e9)
        yield receive_ns, topic, m.serialize(msg)


def _gnss_records(
    spec: BagSpec, m: _Messages, rng: np.random.Generator, topic: str, out: Written
) -> Iterator[Record]:
    times = _stamps(rng, RATES_HZ["gnss"], spec.duration_s, OTHER_JITTER_S)
    if spec.gnss_gap_s is not None:
        lo, hi = spec.gnss_gap_s
        times = times[(times < lo) | (times >= hi)]
    east, north, _ = TRAJECTORY.pose(times)
    if spec.gnss_sigma_m:
        east = east + rng.normal(0.0, spec.gnss_sigma_m, len(times))
        north = north + rng.normal(0.0, spec.gnss_sigma_m, len(times))
    out.gnss_t_ns = np.array([_ns(spec, t) for t in times], np.int64)
    bad = {index: (lat, lon) for index, lat, lon in spec.gnss_bad_fixes}
    for index, (t, e, n) in enumerate(zip(times, east, north, strict=True)):
        lat, lon = bad.get(index, enu_to_latlon(float(e), float(n)))
        msg = m.new(
            "sensor_msgs/msg/NavSatFix",
            header=m.header(_ns(spec, t), "gps"),
            status=m.new("sensor_msgs/msg/NavSatStatus", status=0, service=1),
            latitude=lat,
            longitude=lon,
            altitude=ALT0_M,
            position_covariance=np.zeros(9),
            position_covariance_type=0,
        )
        receive_ns = spec.start_ns + round((t + rng.uniform(0.01, 0.05)) * 1e9)
        yield receive_ns, topic, m.serialize(msg)


def enu_to_latlon(east_m: float, north_m: float) -> tuple[float, float]:
    """Small-area conversion around (LAT0, LON0): enough for a few hundred metres of test drive."""
    lat = LAT0_DEG + math.degrees(north_m / EARTH_RADIUS_M)
    lon = LON0_DEG + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(LAT0_DEG))))
    return lat, lon


# --- writing ----------------------------------------------------------------------------------

TOPIC_TYPES = {
    "/vehicle/steering_report": "dbw_mkz_msgs/msg/SteeringReport",
    "/vehicle/brake_info_report": "dbw_mkz_msgs/msg/BrakeInfoReport",
    "/vehicle/throttle_report": "dbw_mkz_msgs/msg/ThrottleReport",
    "/vehicle/brake_report": "dbw_mkz_msgs/msg/BrakeReport",
    "/vehicle/gear_report": "dbw_mkz_msgs/msg/GearReport",
    "/vehicle/twist": "geometry_msgs/msg/TwistStamped",
}


def _msgtype(topic: str) -> str:
    if topic in TOPIC_TYPES:
        return TOPIC_TYPES[topic]
    if topic.endswith("/compressed"):
        return "sensor_msgs/msg/CompressedImage"
    if topic.endswith("image_color"):
        return "sensor_msgs/msg/Image"
    if "imu" in topic:
        return "sensor_msgs/msg/Imu"
    return "sensor_msgs/msg/NavSatFix"


def write_drive(folder: Path, spec: BagSpec = BagSpec(), stem: str = "2016-11-18-10-00-00") -> Written:
    """Write the bag(s) of one drive into `folder` (created); returns paths and ground truth."""
    folder.mkdir(parents=True, exist_ok=True)
    store = typestore(spec.steering_definition)
    messages = _Messages(store)
    rng = np.random.default_rng(spec.seed)
    out = Written(paths=[], camera_t_ns={}, frame_index={})
    camera = sorted(_camera_records(spec, messages, rng, out))
    vehicle = sorted(_vehicle_records(spec, messages, rng, out))
    for name, records in _split(spec, stem, camera, vehicle):
        path = folder / f"{name}.bag"
        _write_bag(path, records, store, spec.compression, out)
        out.paths.append(path)
    return out


def _split(
    spec: BagSpec, stem: str, camera: list[Record], vehicle: list[Record]
) -> list[tuple[str, list[Record]]]:
    if spec.split == "sensor":
        return [(f"{stem}_camera", camera), (f"{stem}_vehicle", vehicle)]
    merged = sorted(camera + vehicle)
    if spec.split == "time":
        middle = spec.start_ns + round(spec.duration_s / 2 * 1e9)
        return [
            (f"{stem}_0", [r for r in merged if r[0] < middle]),
            (f"{stem}_1", [r for r in merged if r[0] >= middle]),
        ]
    return [(stem, merged)]


def _write_bag(
    path: Path, records: list[Record], store: Typestore, compression: Compression, out: Written
) -> None:
    writer = Writer(path)
    if compression != "none":
        writer.set_compression(Writer.CompressionFormat[compression.upper()])
    with writer:
        connections: dict[str, Connection] = {}
        for t_ns, topic, data in records:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, _msgtype(topic), typestore=store)
                out.connections[topic] = (connections[topic].msgtype, connections[topic].digest)
            writer.write(connections[topic], t_ns, data)


def write_empty_bag(path: Path) -> Path:
    """A valid, indexed bag with no connections and no messages."""
    with Writer(path):
        pass
    return path


def write_ros2_drive(path: Path, storage: Literal["mcap", "sqlite3"] = "mcap", seconds: float = 1.0) -> Path:
    """A ROS2 bag folder (rosbag2 version 9) with a JPEG camera at 20 Hz and an IMU at 100 Hz."""
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    store = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    m = _Messages(store)
    with Writer2(path, version=9, storage_plugin=plugin) as writer:
        cam = writer.add_connection("/camera/compressed", "sensor_msgs/msg/CompressedImage", typestore=store)
        imu = writer.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store)
        records = []
        for i, t in enumerate(np.arange(0.0, seconds, 0.05)):
            header = m.new(
                "std_msgs/msg/Header", stamp=_time(store, START_NS + round(t * 1e9)), frame_id="cam"
            )
            msg = m.new(
                "sensor_msgs/msg/CompressedImage",
                header=header,
                format="jpeg",
                data=np.frombuffer(jpeg(frame_bgr(i, float(t))), np.uint8),
            )
            records.append(
                (START_NS + round((t + 0.01) * 1e9), cam, store.serialize_cdr(msg, msg.__msgtype__))
            )
        for t in np.arange(0.0, seconds, 0.01):
            header = m.new(
                "std_msgs/msg/Header", stamp=_time(store, START_NS + round(t * 1e9)), frame_id="imu"
            )
            msg = m.new(
                "sensor_msgs/msg/Imu",
                header=header,
                orientation=m.new("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=np.zeros(9),
                angular_velocity=m.vector3(0.0, 0.0, 0.1),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=m.vector3(0.5, 0.0, 9.81),
                linear_acceleration_covariance=np.zeros(9),
            )
            records.append(
                (START_NS + round((t + 0.002) * 1e9), imu, store.serialize_cdr(msg, msg.__msgtype__))
            )
        for t_ns, conn, data in sorted(records, key=lambda r: r[0]):
            writer.write(conn, t_ns, data)
    return path


def _time(store: Typestore, t_ns: int) -> Any:
    return store.types["builtin_interfaces/msg/Time"](sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


def unindex(path: Path) -> Path:
    """Zero the bag header's index_pos, as a recorder that died before closing leaves it."""
    data = bytearray(path.read_bytes())
    at = data.index(b"index_pos=", 0, 4096) + len(b"index_pos=")
    data[at : at + 8] = bytes(8)
    path.write_bytes(bytes(data))
    return path
