"""`karnet ingest udacity` against its peers on one generated Udacity-shaped bag, in one call.

Every tool runs as its own process, timed from start to exit (interpreter start and imports included),
the tools interleaved round by round so that load from other processes hits all alike; medians over
--repeats rounds. The peers run in a scratch environment of their own (--peers-venv, created and filled
with pip on first use), never in karnet's:

- floor: rosbags AnyReader, camera topic only, cv2 decode grey + centre crop + INTER_AREA 256x256 + PNG
  level 1, one thread (cv2.setNumThreads(1)), nothing written;
- rosbags-dataframe: `get_dataframe` for 4 topics (IMU, steering, GNSS, brake info) written with pandas
  to Parquet, plus the same image work on the camera topic;
- bagpy: `bagreader.message_by_topic` for the 4 topics and the camera (CSV files; JPEG bytes as text,
  nothing decoded): the published KARNet code's path. It reads an uncompressed copy (the same messages):
  ROS's `rosbag` reads no lz4 chunks without `roslz4`, which pip does not install;
- karnet: `karnet ingest udacity` with its defaults (and with --threads 1, for the pool's share).

    python benchmarks/ingest_peers.py [--seconds 60] [--repeats 5] [--peers-venv /tmp/peers-venv]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

from bench_env import load_average

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # the test factory

CAMERA = "/center_camera/image_color/compressed"
TOPICS = (
    "/vehicle/imu/data_raw",
    "/vehicle/steering_report",
    "/vehicle/gps/fix",
    "/vehicle/brake_info_report",
)
PEERS = ("rosbags-dataframe", "bagpy", "opencv-python-headless", "pyarrow", "pandas")

IMAGE_WORK = """
import cv2, numpy as np
cv2.setNumThreads(1)
def image_work(data):
    grey = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    h, w = grey.shape
    s = min(h, w); top, left = (h - s) // 2, (w - s) // 2
    square = cv2.resize(grey[top:top + s, left:left + s], (256, 256), interpolation=cv2.INTER_AREA)
    return cv2.imencode(".png", square, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1]
"""

FLOOR = (
    IMAGE_WORK
    + """
import sys
from pathlib import Path
from rosbags.highlevel import AnyReader
with AnyReader([Path(sys.argv[1])]) as reader:
    conns = [c for c in reader.connections if c.topic == sys.argv[2]]
    for conn, t, raw in reader.messages(connections=conns):
        image_work(bytes(reader.deserialize(raw, conn.msgtype).data))
"""
)

DATAFRAME = (
    IMAGE_WORK
    + """
import sys
from pathlib import Path
from rosbags.highlevel import AnyReader
from rosbags.dataframe import get_dataframe
bag, camera, out, *topics = sys.argv[1:]
FIELDS = {  # the fields karnet reads
    "/vehicle/imu/data_raw": [f"{v}.{a}" for v in ("angular_velocity", "linear_acceleration") for a in "xyz"]
    + [f"orientation.{a}" for a in "xyzw"],
    "/vehicle/steering_report": ["steering_wheel_angle", "speed"],
    "/vehicle/gps/fix": ["latitude", "longitude", "altitude"],
    "/vehicle/brake_info_report": ["accel_over_ground"],
}
with AnyReader([Path(bag)]) as reader:
    for topic in topics:
        conn = next(c for c in reader.connections if c.topic == topic)
        get_dataframe(reader, topic, FIELDS[topic]).to_parquet(Path(out) / (topic.strip("/").replace("/", "_") + ".parquet"))
    conns = [c for c in reader.connections if c.topic == camera]
    for conn, t, raw in reader.messages(connections=conns):
        image_work(bytes(reader.deserialize(raw, conn.msgtype).data))
"""
)

BAGPY = """
import sys, shutil
from pathlib import Path
import bagpy
bag, out, *topics = sys.argv[1:]
copy = Path(out) / Path(bag).name
shutil.copy(bag, copy)  # bagpy writes its CSVs next to the bag
reader = bagpy.bagreader(str(copy))
for topic in topics:
    reader.message_by_topic(topic)
"""


def peers_python(venv: Path) -> Path | str:
    """The scratch venv's python, made and filled on first use; a reason string if it cannot be."""
    python = venv / "bin" / "python"
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    missing = subprocess.run(
        [str(python), "-c", "import rosbags.dataframe, bagpy, cv2, pyarrow"], capture_output=True
    )
    if missing.returncode:
        done = subprocess.run(
            [str(python), "-m", "pip", "install", "-q", *PEERS], capture_output=True, text=True
        )
        if done.returncode:
            return f"pip install failed: {done.stderr.strip().splitlines()[-1:]}"
    return python


def timed(argv: list[str], out: Path) -> float:
    """Wall seconds of `argv` run in the empty folder `out`; a karnet --out is emptied first."""
    out.mkdir(parents=True)
    if "--out" in argv:
        shutil.rmtree(Path(argv[argv.index("--out") + 1]).parent, ignore_errors=True)
    start = time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True, cwd=out)
    elapsed = time.perf_counter() - start
    if done.returncode:
        raise RuntimeError(f"{argv[:4]} failed: {done.stderr.strip()[-600:]}")
    return elapsed


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--peers-venv", type=Path, default=Path("/tmp/peers-venv"))
    parser.add_argument(
        "--skip", nargs="*", default=[], help="tools to leave out (floor, dataframe, bagpy, ...)"
    )
    args = parser.parse_args()

    from tests.karnet_data import bag_factory as bf

    work = Path(tempfile.mkdtemp(prefix="peers-"))
    bf.write_drive(work / "drive", bf.BagSpec(duration_s=args.seconds, compression="lz4", texture=12.0))
    (bag,) = sorted((work / "drive").glob("*.bag"))
    # bagpy's rosbag reads no lz4 chunks without ROS's roslz4: it gets the same messages uncompressed
    bf.write_drive(work / "plain", bf.BagSpec(duration_s=args.seconds, compression="none", texture=12.0))
    (plain,) = sorted((work / "plain").glob("*.bag"))
    python = peers_python(args.peers_venv)
    karnet = [str(Path(sys.executable).parent / "karnet"), "ingest", "udacity", str(work / "drive"), "--out"]
    tools: dict[str, list[str] | str] = {
        "karnet ingest udacity (defaults)": [*karnet, str(work / "k" / "ds")],
        "karnet ingest udacity --threads 1": [*karnet, str(work / "k1" / "ds"), "--threads", "1"],
        "floor": [sys.executable, "-c", FLOOR, str(bag), CAMERA],
    }
    if isinstance(python, str):
        tools["dataframe"] = tools["bagpy"] = python
    else:
        tools["dataframe"] = [str(python), "-c", DATAFRAME, str(bag), CAMERA, ".", *TOPICS]
        tools["bagpy"] = [str(python), "-c", BAGPY, str(plain), ".", *TOPICS, CAMERA]
    tools = {name: argv for name, argv in tools.items() if name not in args.skip}
    walls: dict[str, list[float]] = {name: [] for name, argv in tools.items() if not isinstance(argv, str)}
    for _ in range(args.repeats):
        for name in walls:
            argv = tools[name]
            assert not isinstance(argv, str)
            walls[name].append(timed(argv, work / "out" / str(len(walls[name])) / name.replace(" ", "_")))
    load = load_average()
    print(f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.machine()}, {len(os.sched_getaffinity(0))} cores, "
          f"load average {load}; {args.seconds:g}-s bag, medians of {args.repeats} interleaved rounds")  # fmt: skip
    floor = statistics.median(walls["floor"]) if "floor" in walls else float("nan")
    print("| tool | wall (median) | runs | vs floor |\n|---|---:|---|---:|")
    for name, argv in tools.items():
        if isinstance(argv, str):
            print(f"| {name} | not run: {argv} | | |")
            continue
        median = statistics.median(walls[name])
        runs = ", ".join(f"{w:.2f}" for w in walls[name])
        print(f"| {name} | {median:.2f} s | {runs} | {median / floor:.2f} |")
    shutil.rmtree(work)


if __name__ == "__main__":
    main()
